"""The ``spherepatch_volpath`` integrator: Mitsuba's volumetric path tracer ``volpath``
(``src/integrators/volpath.cpp``), written in Python on the smooth-scene query layer
(:mod:`sphere_patch.mitsuba.query`), so that exact-mode ``spherepatch`` shapes are surfaces of the
scene and may bound media.

Parameters: :data:`sphere_patch.mitsuba.parameters.VOLPATH`, those of ``spherepatch_path`` (listed in
``docs/plugins.md``).

As ``volpath``: free-flight sampling of one colour channel (RGB variants) or of the hero
wavelength (spectral variants) by delta tracking, with null scattering in heterogeneous
media (``gridvolume`` densities); emitter sampling at surfaces and at medium scattering
events (where the medium asks for it), the transmittance to the emitter estimated by ratio
tracking through media and null-interface surfaces; BSDF and phase-function sampling,
combined with emitter sampling by multiple importance sampling; Russian roulette;
``interior``/``exterior`` media on any shape (``spherepatch`` ones included), the sensor's
medium, and shapes with a ``null`` BSDF that only bound a medium; area emitters on
``spherepatch`` shapes, sampled on the smooth surface by area (the query layer's
``sample_emitter_direction``), the shadow rays' transmittance tracked up to the surface.
One emitter sample per vertex serves both a surface and a medium vertex (``volpath`` draws
them in two branches of the same loop), which changes the order of the random numbers, not
the estimate.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .integrator import mis_weight
from .parameters import VOLPATH
from .query import smooth_scene


def index_spectrum(spec, idx):
    """The component ``idx`` of an RGB spectrum (the first one, the hero wavelength, in
    spectral variants), as Mitsuba's ``index_spectrum``."""
    m = spec[0]
    if mi.is_rgb:
        m = dr.select(idx == 1, spec[1], m)
        m = dr.select(idx == 2, spec[2], m)
    return m


def mueller(spec):
    """An unpolarized spectrum (a medium's coefficients, a transmittance) as a factor of the
    throughput: the depolarizer in polarized variants, where the throughput is a Mueller
    matrix (C++ converts implicitly; Python does not), the spectrum itself otherwise."""
    return mi.depolarizer(spec) if mi.is_polarized else spec


def make_volpath_class(base):
    """The integrator class for the current Mitsuba variant; ``base`` provides the
    constructor's shared parameters (:func:`sphere_patch.mitsuba.integrator.make_integrator_class`)."""

    class SpherePatchVolpathIntegrator(base):
        __doc__ = __doc__
        plugin_name = "spherepatch_volpath"
        parameters = VOLPATH   # what the (base class's) constructor reads
        sees_spherepatch = True       # sphere_patch.mitsuba.checks.check_integrator
        renders_media = True

        def to_string(self):
            return (f"SpherePatchVolpathIntegrator[max_depth={self.max_depth}, "
                    f"rr_depth={self.rr_depth}, shading={self.shading!r}]")

        # (``sample``, the base class's, records this with OptimizeLoops off: one recording)
        @dr.syntax
        def _sample(self, scene, sampler, ray, medium, active):
            smooth = self.smooth(scene)
            max_depth = self.max_depth if self.max_depth >= 0 else 2 ** 32 - 1
            ctx = mi.BSDFContext()
            phase_ctx = mi.PhaseFunctionContext(sampler)

            # valid (alpha 1) everywhere while a visible environment stands behind
            valid_ray = mi.Bool(not self.hide and scene.environment() is not None)
            ray = mi.Ray3f(ray)                        # the current ray segment
            eta = mi.Float(1.0)                        # radiance scale from refraction
            throughput = mi.Spectrum(1.0)              # path throughput weight
            result = mi.Spectrum(0.0)                  # radiance accumulated
            medium = dr.zeros(mi.MediumPtr) if medium is None else mi.MediumPtr(medium)
            mei = dr.zeros(mi.MediumInteraction3f)     # the last medium interaction sampled
            specular_chain = mi.Bool(active) & (not self.hide)  # only delta lobes so far
            depth = mi.UInt32(0)                       # scattering events (not null ones)
            channel = mi.UInt32(0)                     # colour channel of distance sampling
            if mi.is_rgb:
                n = dr.size_v(mi.Spectrum)
                channel = mi.UInt32(dr.minimum(sampler.next_1d(active) * n, n - 1))
            si = dr.zeros(mi.SurfaceInteraction3f)     # the next surface along the ray
            here = smooth.nowhere()                    # where si lies on a patch
            departure = smooth.nowhere()               # where ray leaves a patch
            needs_intersection = mi.Bool(True)         # si is not yet that of ray
            last_scatter_event = dr.zeros(mi.Interaction3f)  # for the emitter's MIS pdf
            last_scatter_direction_pdf = mi.Float(1.0)
            active = mi.Bool(active)

            # (read-only names outside the loop state: one recording, the base class's sample)
            while dr.hint(active, label="spherepatch_volpath",
                          exclude=[ctx, max_depth, phase_ctx, scene, self, smooth]):
                # ------------------ termination of paths --------------------
                active &= dr.any(mi.unpolarized_spectrum(throughput) != 0.0)
                q = dr.minimum(dr.max(mi.unpolarized_spectrum(throughput)) * dr.square(eta), 0.95)
                perform_rr = depth > self.rr_depth
                active &= (sampler.next_1d(active) < q) | ~perform_rr
                throughput[perform_rr] *= dr.rcp(dr.detach(q))
                active &= depth < max_depth

                # ------------------- sampling the RTE -----------------------
                active_medium = active & (medium != None)  # noqa: E711 (a Dr.Jit pointer test)
                active_surface = active & ~active_medium
                is_spectral = active_medium & medium.has_spectral_extinction()
                not_spectral = ~is_spectral & active_medium

                mei = medium.sample_interaction(ray, sampler.next_1d(active_medium), channel,
                                                active_medium)
                ray.maxt[active_medium & medium.is_homogeneous() & mei.is_valid()] = mei.t
                intersect = needs_intersection & active_medium
                si_m, here_m = smooth.ray_intersect(ray, intersect, departure)
                # as volpath: rays of the first segment see through area emitters
                if dr.hint(self.hide, mode="scalar"):
                    si_m, here_m = smooth.skip_area_emitters(ray, si_m, here_m,
                                                             intersect & (depth == 0))
                si[intersect] = si_m
                here = dr.select(intersect, here_m, here)
                needs_intersection &= ~active_medium

                mei.t[active_medium & (si.t < mei.t)] = dr.inf
                tr, free_flight_pdf = medium.transmittance_eval_pdf(mei, si, is_spectral)
                tr_pdf = index_spectrum(free_flight_pdf, channel)
                throughput[is_spectral] *= mueller(dr.select(tr_pdf > 0.0, tr / tr_pdf, 0.0))

                escaped_medium = active_medium & ~mei.is_valid()
                active_medium &= mei.is_valid()

                # null and real scattering events
                null_scatter = sampler.next_1d(active_medium) >= (
                    index_spectrum(mei.sigma_t, channel) / index_spectrum(mei.combined_extinction, channel))
                act_null_scatter = null_scatter & active_medium
                act_medium_scatter = ~act_null_scatter & active_medium
                throughput[is_spectral & act_null_scatter] *= mueller(
                    mei.sigma_n * index_spectrum(mei.combined_extinction, channel)
                    / index_spectrum(mei.sigma_n, channel))
                depth[act_medium_scatter] += 1
                last_scatter_event[act_medium_scatter] = mi.Interaction3f(mei)

                # no lighting estimate past the last bounce
                active &= depth < max_depth
                act_medium_scatter &= active

                # a null event moves the ray on; the surface ahead stays the same
                ray.o[act_null_scatter] = mei.p
                si.t[act_null_scatter] = si.t - mei.t
                departure = dr.select(act_null_scatter, smooth.nowhere(), departure)

                throughput[is_spectral & act_medium_scatter] *= mueller(
                    mei.sigma_s * index_spectrum(mei.combined_extinction, channel)
                    / index_spectrum(mei.sigma_t, channel))
                throughput[not_spectral & act_medium_scatter] *= mueller(mei.sigma_s / mei.sigma_t)

                phase = mei.medium.phase_function()
                sample_emitters = mei.medium.use_emitter_sampling()
                valid_ray |= act_medium_scatter
                specular_chain &= ~act_medium_scatter
                specular_chain |= act_medium_scatter & ~sample_emitters
                active_e_medium = act_medium_scatter & sample_emitters

                # ---------------- surface interactions ----------------------
                active_surface |= escaped_medium
                intersect = active_surface & needs_intersection
                si_s, here_s = smooth.ray_intersect(ray, intersect, departure)
                if dr.hint(self.hide, mode="scalar"):
                    si_s, here_s = smooth.skip_area_emitters(ray, si_s, here_s,
                                                             intersect & (depth == 0))
                si[intersect] = si_s
                here = dr.select(intersect, here_s, here)

                # emitters met by the ray
                ray_from_camera = active_surface & (depth == 0)
                count_direct = ray_from_camera | specular_chain
                emitter = si.emitter(scene)
                active_e = active_surface & (emitter != None)  # noqa: E711
                if dr.hint(self.hide, mode="scalar"):
                    active_e &= depth != 0
                ds = mi.DirectionSample3f(scene, si, last_scatter_event)
                emitter_pdf = smooth.pdf_emitter_direction(last_scatter_event, ds,
                                                           active_e & ~count_direct, at=here)
                emitted = emitter.eval(si, active_e)
                contrib = dr.select(count_direct, throughput * emitted,
                                    throughput * mis_weight(last_scatter_direction_pdf, emitter_pdf)
                                    * emitted)
                result[active_e] += contrib

                active_surface &= si.is_valid()
                bsdf = si.bsdf(ray)
                active_e_surface = (active_surface & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                                    & (depth + 1 < max_depth))

                # --------- emitter sampling (medium or surface vertex) ------
                active_e = active_e_medium | active_e_surface
                emitted, ds = self.sample_emitter(smooth, mei, si, here, active_e_medium,
                                                  active_e_surface, scene, sampler, medium,
                                                  channel, active_e)
                phase_val, phase_pdf = phase.eval_pdf(phase_ctx, mei, ds.d, active_e_medium)
                wo = si.to_local(ds.d)
                bsdf_val, bsdf_pdf = bsdf.eval_pdf(ctx, si, wo, active_e_surface)
                # (polarized variants: Mueller matrices into the world's Stokes frames, as in
                # Mitsuba's volpath; the identity otherwise)
                bsdf_val = si.to_world_mueller(bsdf_val, -wo, si.wi)
                value = dr.select(active_e_surface, bsdf_val, phase_val)
                pdf = dr.select(ds.delta, 0.0, dr.select(active_e_surface, bsdf_pdf, phase_pdf))
                result[active_e] += throughput * value * mis_weight(ds.pdf, pdf) * emitted

                # ----------------- phase function sampling ------------------
                phase[~act_medium_scatter] = dr.zeros(mi.PhaseFunctionPtr)
                wo_m, phase_weight, phase_pdf = phase.sample(
                    phase_ctx, mei, sampler.next_1d(act_medium_scatter),
                    sampler.next_2d(act_medium_scatter), act_medium_scatter)
                act_medium_scatter &= phase_pdf > 0.0
                ray[act_medium_scatter] = mei.spawn_ray(wo_m)
                departure = dr.select(act_medium_scatter, smooth.nowhere(), departure)
                needs_intersection |= act_medium_scatter
                last_scatter_direction_pdf[act_medium_scatter] = phase_pdf
                throughput[act_medium_scatter] *= phase_weight

                # ---------------------- BSDF sampling -----------------------
                bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(active_surface),
                                              sampler.next_2d(active_surface), active_surface)
                bsdf_weight = si.to_world_mueller(bsdf_weight, -bs.wo, si.wi)
                throughput[active_surface] *= bsdf_weight
                eta[active_surface] *= bs.eta
                ray[active_surface] = si.spawn_ray(si.to_world(bs.wo))
                departure = dr.select(active_surface, here, departure)
                needs_intersection |= active_surface

                non_null_bsdf = active_surface & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
                depth[non_null_bsdf] += 1
                last_scatter_event[non_null_bsdf] = mi.Interaction3f(si)
                last_scatter_direction_pdf[non_null_bsdf] = bs.pdf

                valid_ray |= non_null_bsdf
                specular_chain |= non_null_bsdf & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                specular_chain &= ~(active_surface & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Smooth))
                has_medium_trans = active_surface & si.is_medium_transition()
                medium[has_medium_trans] = si.target_medium(ray.d)
                active &= active_surface | active_medium

            return result, valid_ray, []

        @dr.syntax
        def sample_emitter(self, smooth, mei, si, here, active_medium, active_surface, scene,
                           sampler, medium, channel, active):
            """``(emitted, ds)``: an emitter sample seen from the medium vertex ``mei`` (where
            ``active_medium``) or the surface vertex ``si`` (where ``active_surface``), its
            value weighted by the transmittance to it (ratio tracking through media and
            null-BSDF surfaces), as ``volpath``'s ``sample_emitter``."""
            active = mi.Bool(active)
            ref = dr.zeros(mi.Interaction3f)
            ref[active_medium] = mi.Interaction3f(mei)
            ref[active_surface] = mi.Interaction3f(si)
            ds, emitter_val = smooth.sample_emitter_direction(ref, sampler.next_2d(active),
                                                              False, active)
            emitter_val[ds.pdf == 0.0] = 0.0
            active &= ds.pdf != 0.0

            ray = smooth.spawn_ray_to(ref, ds, active)
            max_dist = mi.Float(ray.maxt)
            # leaving through the current medium's boundary
            medium = dr.select(active, medium, dr.zeros(mi.MediumPtr))
            medium[active_surface & si.is_medium_transition()] = si.target_medium(ray.d)
            departure = dr.select(active_surface, here, smooth.nowhere())

            total_dist = mi.Float(0.0)                 # along the segment so far
            si_n = dr.zeros(mi.SurfaceInteraction3f)   # the next surface along it
            here_n = smooth.nowhere()                  # where si_n lies on a patch
            needs_intersection = mi.Bool(True)
            transmittance = mi.Spectrum(1.0)
            while dr.hint(active, label="spherepatch_volpath_nee",
                          exclude=[channel, ds, max_dist, smooth]):
                remaining_dist = max_dist - total_dist
                ray.maxt = remaining_dist
                active &= remaining_dist > 0.0

                active_medium = active & (medium != None)  # noqa: E711
                active_surface = active & ~active_medium

                m = medium.sample_interaction(ray, sampler.next_1d(active_medium), channel,
                                              active_medium)
                ray.maxt[active_medium & medium.is_homogeneous() & m.is_valid()] = \
                    dr.minimum(m.t, remaining_dist)
                intersect = needs_intersection & active_medium
                s, h = smooth.ray_intersect(ray, intersect, departure)
                si_n[intersect] = s
                here_n = dr.select(intersect, h, here_n)
                m.t[active_medium & (si_n.t < m.t)] = dr.inf
                needs_intersection &= ~active_medium

                is_spectral = medium.has_spectral_extinction() & active_medium
                not_spectral = ~is_spectral & active_medium
                t = dr.minimum(remaining_dist, dr.minimum(m.t, si_n.t)) - m.mint
                tr = dr.exp(-t * m.combined_extinction)
                free_flight_pdf = dr.select((si_n.t < m.t) | (m.t > remaining_dist), tr,
                                            tr * m.combined_extinction)
                tr_pdf = index_spectrum(free_flight_pdf, channel)
                transmittance[is_spectral] *= mueller(dr.select(tr_pdf > 0.0, tr / tr_pdf, 0.0))

                # exceeding the segment by medium sampling
                total_dist[active_medium & (m.t > remaining_dist) & m.is_valid()] = ds.dist
                m.t[active_medium & (m.t > remaining_dist)] = dr.inf

                escaped_medium = active_medium & ~m.is_valid()
                active_medium &= m.is_valid()
                is_spectral &= active_medium
                not_spectral &= active_medium
                total_dist[active_medium] += m.t

                ray.o[active_medium] = m.p
                departure = dr.select(active_medium, smooth.nowhere(), departure)
                si_n.t[active_medium] = si_n.t - m.t
                transmittance[is_spectral] *= mueller(m.sigma_n)
                transmittance[not_spectral] *= mueller(m.sigma_n / m.combined_extinction)

                # surfaces on the way: null-BSDF ones let light through
                intersect = active_surface & needs_intersection
                s, h = smooth.ray_intersect(ray, intersect, departure)
                si_n[intersect] = s
                here_n = dr.select(intersect, h, here_n)
                needs_intersection &= ~intersect
                active_surface |= escaped_medium
                total_dist[active_surface] += si_n.t

                active_surface &= si_n.is_valid() & active & ~active_medium
                bsdf = si_n.bsdf(ray)
                transmittance[active_surface] *= si_n.to_world_mueller(
                    bsdf.eval_null_transmission(si_n, active_surface), si_n.wi, si_n.wi)

                ray[active_surface] = si_n.spawn_ray(ray.d)
                departure = dr.select(active_surface, here_n, departure)
                ray.maxt = remaining_dist
                needs_intersection |= active_surface

                active &= (active_medium | active_surface) & dr.any(
                    mi.unpolarized_spectrum(transmittance) != 0.0)
                has_medium_trans = active_surface & si_n.is_medium_transition()
                medium[has_medium_trans] = si_n.target_medium(ray.d)

            return transmittance * emitter_val, ds

    return SpherePatchVolpathIntegrator
