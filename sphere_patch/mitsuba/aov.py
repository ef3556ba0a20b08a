"""The ``spherepatch_aov`` integrator: Mitsuba's ``aov`` (``src/integrators/aov.cpp``) of the
smooth surfaces, its interactions from the query layer (:mod:`sphere_patch.mitsuba.query`).

Parameters: :data:`sphere_patch.mitsuba.parameters.AOV` (listed in ``docs/plugins.md``).

The channels are named and ordered as ``aov`` names them (nested integrators first, then
the types), and the image ``mi.render`` returns is laid out as ``aov``'s: each nested
integrator's image (its base channels and its own AOVs), then the AOV types. On a
``spherepatch`` surface ``prim_index`` is the face of the shape's mesh and ``uv`` the
mesh's texture coordinates (Mitsuba's ``(b1, b2)`` barycentrics without them), interpolated
over the patch; ``dp_du``/``dp_dv`` are the smooth surface's. Where the camera ray meets
nothing every AOV is 0, as in ``aov``.

Differences from ``aov``: the nested integrators are sampled along the same camera rays in
one pass (``aov`` renders each in a pass of its own): the same estimate, other random
numbers. ``sh_normal`` is the interaction's shading frame; ``aov`` asks the BSDF, which
differs only for ``normalmap``/``bumpmap`` BSDFs (not in Mitsuba's Python API).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..errors import SceneError
from . import properties
from .parameters import AOV
from .query import smooth_scene

#: AOV type -> channel suffixes, as aov.cpp names them.
AOV_TYPES = {
    "albedo": ("R", "G", "B"), "depth": ("T",), "position": ("X", "Y", "Z"),
    "uv": ("U", "V"), "geo_normal": ("X", "Y", "Z"), "sh_normal": ("X", "Y", "Z"),
    "dp_du": ("X", "Y", "Z"), "dp_dv": ("X", "Y", "Z"), "duv_dx": ("U", "V"),
    "duv_dy": ("U", "V"), "prim_index": ("I",), "shape_index": ("I",),
}


def parse_aovs(text, where="spherepatch_aov"):
    """``[(name, type)]`` of an ``aovs`` string, with a clear error for a bad entry."""
    out = []
    for token in filter(None, (t.strip() for t in str(text).split(","))):
        item = token.split(":")
        if len(item) != 2 or not item[0]:
            raise ValueError(f"{where}: invalid AOV specification {token!r}: expected "
                             "'name:type'")
        if item[1] not in AOV_TYPES:
            raise ValueError(f"{where}: invalid AOV type {item[1]!r}; choose from "
                             f"{', '.join(AOV_TYPES)}")
        out.append((item[0], item[1]))
    return out


def to_color(spec, wavelengths, active):
    """A spectrum as linear sRGB (Mitsuba's ``spectrum_to_color3f`` of aov.cpp): as is in
    RGB variants, the one value thrice in mono ones, integrated against the CIE curves
    (wavelengths drawn by ``sample_rgb_spectrum``) in spectral ones."""
    spec = mi.unpolarized_spectrum(spec)
    if mi.is_rgb:
        return mi.Color3f(spec)
    if mi.is_monochromatic:
        return mi.Color3f(spec[0])
    pdf = mi.pdf_rgb_spectrum(wavelengths)
    spec = spec * dr.select(pdf != 0.0, dr.rcp(pdf), 0.0)
    xyz = mi.Color3f(0.0)
    for k in range(dr.size_v(mi.Spectrum)):
        xyz += mi.cie1931_xyz(wavelengths[k]) * spec[k]
    # the mean over the wavelengths, in units where Y of the unit spectrum is 1
    xyz *= mi.MI_CIE_Y_NORMALIZATION / dr.size_v(mi.Spectrum)
    return dr.select(active, mi.xyz_to_srgb(xyz), 0.0)


def make_aov_class():
    """The integrator class for the current Mitsuba variant."""

    class SpherePatchAOVIntegrator(mi.SamplingIntegrator):
        __doc__ = __doc__
        plugin_name = "spherepatch_aov"
        sees_spherepatch = True       # sphere_patch.mitsuba.checks.check_integrator
        renders_media = True          # surface AOVs see no media (as aov's); nested
                                      # integrators are checked themselves

        def __init__(self, props):
            super().__init__(props)
            read = properties.reader(props, AOV, "spherepatch_aov")
            self.types = parse_aovs(read("aovs"))
            self.shading = read("shading")
            if self.shading not in ("true", "vertex"):
                raise SceneError(f"spherepatch_aov: shading must be 'true' or 'vertex', got "
                                 f"{self.shading!r}")
            self.nested, self.nested_names = [], []
            for name, obj in props.objects():
                if not isinstance(obj, mi.SamplingIntegrator):
                    raise ValueError(f"spherepatch_aov: child object {name!r} must be an "
                                     "integrator (a SamplingIntegrator)")
                self.nested.append(obj)
                self.nested_names.append(name)
            self.names = []
            for name, it in zip(self.nested_names, self.nested):
                self.names += [f"{name}.{c}" for c in "RGBA"]
                self.names += [f"{name}.{a}" for a in it.aov_names()]
            for name, kind in self.types:
                self.names += [f"{name}.{c}" for c in AOV_TYPES[kind]]
            if not self.names:
                mi.Log(mi.LogLevel.Warn, "spherepatch_aov: no AOVs were specified!")
            self._geometry = {}
            for it in self.nested:      # one geometry per scene for all (query.smooth_scene)
                if getattr(it, "sees_spherepatch", False):
                    it._geometry = self._geometry

        def aov_names(self):
            return list(self.names)

        def to_string(self):
            return f"SpherePatchAOVIntegrator[aovs={self.names}]"

        def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
            """As ``aov``'s render: the film holds every channel; the image returned is each
            nested integrator's image, then the AOV types."""
            if isinstance(sensor, int):
                sensor = scene.sensors()[sensor]
            mi.SamplingIntegrator.render(self, scene, sensor, seed, spp, False, False)
            if not develop:
                return mi.TensorXf()
            film = sensor.film()
            # The raw film: the colour channels (R, G, B[, A]), the weight W, then ours in
            # aov_names() order; developing divides by W (0 where no sample landed). Ours are
            # counted from the end: in mono variants the raw film still holds R, G, B while
            # base_channels_count() is 1 (the developed image's Y).
            raw = film.develop(raw=True)
            base = film.base_channels_count()
            h, w, c = raw.shape
            first = c - len(self.names)        # our first channel; W is the one before
            channel = {name: first + k for k, name in enumerate(self.names)}
            keep = []
            for name, it in zip(self.nested_names, self.nested):
                keep += [channel[f"{name}.{c}"] for c in "RGBA"[:base]]
                keep += [channel[f"{name}.{a}"] for a in it.aov_names()]
            for name, kind in self.types:
                keep += [channel[f"{name}.{c}"] for c in AOV_TYPES[kind]]
            pixel = dr.arange(mi.UInt32, h * w)
            weight = dr.gather(mi.Float, raw.array, pixel * c + first - 1)
            index = dr.tile(mi.UInt32(keep), h * w) + dr.repeat(pixel, len(keep)) * c
            inv = dr.repeat(dr.select(weight != 0, dr.rcp(weight), 0.0), len(keep))
            out = mi.TensorXf(dr.gather(mi.Float, raw.array, index) * inv, (h, w, len(keep)))
            if evaluate:
                dr.eval(out)
            return out

        def sample(self, scene, sampler, ray, medium=None, active=True):
            # tangents evaluated at the hit itself (query.SmoothScene: exact_jet)
            smooth = smooth_scene(scene, self._geometry, self.shading, exact_jet=True)
            result, valid, aovs = mi.Spectrum(0.0), mi.Bool(False), []
            for k, it in enumerate(self.nested):
                L, ok, child = it.sample(scene, sampler, ray, medium, active)
                rgb = to_color(L, ray.wavelengths, active)
                aovs += [rgb[0], rgb[1], rgb[2], dr.select(ok, 1.0, 0.0)] + list(child)
                if k == 0:
                    result, valid = L, ok
            if not self.types:
                return result, valid, aovs
            si, _ = smooth.ray_intersect(mi.Ray3f(ray), active)
            hit = mi.Bool(active) & si.is_valid()
            si = dr.select(hit, si, dr.zeros(mi.SurfaceInteraction3f))
            for name, kind in self.types:
                if kind == "albedo":
                    bsdf = si.bsdf(ray)
                    rgb = to_color(bsdf.eval_diffuse_reflectance(si, hit), ray.wavelengths, hit)
                    rgb = dr.select(hit, rgb, 0.0)
                    aovs += [rgb[0], rgb[1], rgb[2]]
                elif kind == "depth":
                    aovs.append(dr.select(hit, si.t, 0.0))
                elif kind == "position":
                    aovs += [si.p.x, si.p.y, si.p.z]
                elif kind == "uv":
                    aovs += [si.uv.x, si.uv.y]
                elif kind == "geo_normal":
                    aovs += [si.n.x, si.n.y, si.n.z]
                elif kind == "sh_normal":
                    aovs += [si.sh_frame.n.x, si.sh_frame.n.y, si.sh_frame.n.z]
                elif kind == "dp_du":
                    aovs += [si.dp_du.x, si.dp_du.y, si.dp_du.z]
                elif kind == "dp_dv":
                    aovs += [si.dp_dv.x, si.dp_dv.y, si.dp_dv.z]
                elif kind in ("duv_dx", "duv_dy"):
                    si.compute_uv_partials(ray)
                    d = si.duv_dx if kind == "duv_dx" else si.duv_dy
                    aovs += [d.x, d.y]
                elif kind == "prim_index":
                    aovs.append(mi.Float(si.prim_index))
                elif kind == "shape_index":
                    # as aov in JIT variants: the shape's registry index (0 where none)
                    aovs.append(mi.Float(dr.reinterpret_array(mi.UInt32, si.shape)))
            return result, valid, aovs

    return SpherePatchAOVIntegrator
