"""The ``spherepatch_path`` integrator: Mitsuba's unidirectional path tracer, with every ray
(camera, BSDF-sampled and shadow rays alike) intersected against the smooth surfaces of the
``spherepatch`` shapes (through the query layer, :mod:`sphere_patch.mitsuba.query`) instead of the
stand-in mesh that Mitsuba holds of them.

Parameters: :data:`sphere_patch.mitsuba.parameters.PATH` (listed in ``docs/plugins.md``).

Like Mitsuba's ``path``: emitter sampling and BSDF sampling combined by multiple importance
sampling (power heuristic), Russian roulette on the throughput, any BSDF, emitter, sensor,
film and sampler. Visibility is tested with the same kernel as the camera rays, so shadows
are cast by the smooth surface. Area emitters on ``spherepatch`` shapes emit from the smooth
surface and are sampled on it by area
(:meth:`sphere_patch.mitsuba.query.SmoothScene.sample_emitter_direction`), with the same pdf on both
sides of the MIS.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..errors import SceneError
from . import properties
from .parameters import PATH
from .query import smooth_scene


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (beta = 2), as in Mitsuba's integrators."""
    a2 = dr.square(pdf_a)
    return dr.detach(dr.select(pdf_a > 0, a2 / dr.fma(pdf_b, pdf_b, a2), 0))


def make_integrator_class(shape_class):
    """The integrator class for the current Mitsuba variant."""
    class SpherePatchPathIntegrator(mi.SamplingIntegrator):
        __doc__ = __doc__
        plugin_name = "spherepatch_path"
        parameters = PATH   # what the constructor reads (sphere_patch.mitsuba.parameters)
        sees_spherepatch = True       # sphere_patch.mitsuba.checks.check_integrator
        renders_media = False

        def __init__(self, props):
            super().__init__(props)
            read = properties.reader(props, self.parameters, self.plugin_name)
            self.max_depth = read("max_depth")
            self.rr_depth = read("rr_depth")
            # (not self.hide_emitters: that is the C++ base class's property)
            self.hide = read("hide_emitters")
            self.shading = read("shading")
            if self.max_depth < -1:
                raise ValueError(f"{self.plugin_name}: max_depth must be -1 or >= 0")
            if self.rr_depth <= 0:
                raise ValueError(f"{self.plugin_name}: rr_depth must be > 0")
            if self.shading not in ("true", "vertex"):
                raise SceneError(f"{self.plugin_name}: shading must be 'true' or 'vertex', got "
                                 f"{self.shading!r}")
            self._geometry = {}

        def smooth(self, scene):
            """The query layer of ``scene`` (:mod:`sphere_patch.mitsuba.query`), built once."""
            return smooth_scene(scene, self._geometry, self.shading)

        def aov_names(self):
            return []

        def to_string(self):
            return (f"SpherePatchPathIntegrator[max_depth={self.max_depth}, "
                    f"rr_depth={self.rr_depth}, shading={self.shading!r}]")

        # ---- the path tracer ----------------------------------------------------------
        def sample(self, scene, sampler, ray, medium=None, active=True):
            # Recorded once per ``mi.render`` call: the loop's state holds what it writes
            # (its read-only names are outside it, ``exclude``), but some of it can stay
            # unchanged, depending on the scene (``eta`` under BSDFs that never refract,
            # the ``duv_dx`` of ``si_prev``): Dr.Jit's OptimizeLoops would then record the
            # whole loop a second time without them, the walk and its Newton loops
            # included (twice the Python tracing time per call; no faster kernel).
            with dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, False):
                return self._sample(scene, sampler, ray, medium, active)

        @dr.syntax
        def _sample(self, scene, sampler, ray, medium, active):
            if dr.hint(self.max_depth == 0, mode="scalar"):
                # as path: nothing, not even the emitters in view, and alpha 0
                return mi.Spectrum(0.0), mi.Bool(False), []
            smooth = self.smooth(scene)
            bsdf_ctx = mi.BSDFContext()
            max_depth = self.max_depth if self.max_depth >= 0 else 2 ** 31 - 1

            ray = mi.Ray3f(ray)
            L = mi.Spectrum(0.0)
            beta = mi.Spectrum(1.0)
            eta = mi.Float(1.0)
            depth = mi.UInt32(0)
            active = mi.Bool(active)
            si_prev = dr.zeros(mi.SurfaceInteraction3f)
            bsdf_pdf_prev = mi.Float(1.0)
            bsdf_delta_prev = mi.Bool(True)
            departure = smooth.nowhere()     # where the ray leaves a patch (camera rays: none)

            while dr.hint(active, label="spherepatch_path",
                          exclude=[bsdf_ctx, max_depth, scene, self, smooth]):
                si, here = smooth.ray_intersect(ray, active, departure)
                if dr.hint(self.hide, mode="scalar"):
                    # as path: camera rays see through area emitters
                    si, here = smooth.skip_area_emitters(ray, si, here, active & (depth == 0))
                bsdf = si.bsdf(ray)

                # ------------------------ direct emission -------------------------
                ds = mi.DirectionSample3f(scene, si=si, ref=si_prev)
                em_pdf = smooth.pdf_emitter_direction(si_prev, ds, ~bsdf_delta_prev, at=here)
                mis = mis_weight(bsdf_pdf_prev, em_pdf)
                # (not `visible = active; visible &= ...`: &= would change `active` in place)
                visible = active & (depth > 0) if self.hide else active
                L += dr.select(visible, beta * mis * ds.emitter.eval(si, visible), 0.0)

                active_next = active & si.is_valid() & (depth + 1 < max_depth)

                # ------------------------ emitter sampling ------------------------
                active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                # (the visibility test leaves from this patch: `here`)
                ds, em_weight = smooth.sample_emitter_direction(si, sampler.next_2d(), True,
                                                                active_em, departure=here)
                active_em &= ds.pdf != 0.0
                wo = si.to_local(ds.d)
                bsdf_val, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
                # (polarized variants: the BSDF's Mueller matrix from its local Stokes frames
                # into the world's, as in Mitsuba's path; the identity otherwise)
                bsdf_val = si.to_world_mueller(bsdf_val, -wo, si.wi)
                mis_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, bsdf_pdf))
                L += dr.select(active_em, beta * mis_em * bsdf_val * em_weight, 0.0)

                # ------------------------- BSDF sampling --------------------------
                bs, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(), sampler.next_2d(),
                                              active_next)
                bsdf_weight = si.to_world_mueller(bsdf_weight, -bs.wo, si.wi)
                ray = si.spawn_ray(si.to_world(bs.wo))
                departure = here
                eta *= bs.eta
                beta *= bsdf_weight
                si_prev = si
                bsdf_pdf_prev = bs.pdf
                bsdf_delta_prev = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)

                # ------------------------ Russian roulette ------------------------
                # depth counts this vertex before the roulette, as in Mitsuba's path
                # (src/integrators/path.cpp), so roulette starts at the same rr_depth
                depth[si.is_valid()] += 1
                beta_max = dr.max(mi.unpolarized_spectrum(beta))
                active_next &= beta_max != 0
                rr_prob = dr.minimum(beta_max * dr.square(eta), 0.95)
                rr_active = depth >= self.rr_depth
                beta[rr_active] *= dr.rcp(rr_prob)
                active_next &= ~rr_active | (sampler.next_1d() < rr_prob)

                active = active_next

            # Valid (alpha 1) where the path met something, and everywhere when a visible
            # environment emitter stands behind, as in Mitsuba's path.
            valid = depth != 0
            if scene.environment() is not None and not self.hide:
                valid = mi.Bool(True)
            return L, valid, []

    return SpherePatchPathIntegrator
