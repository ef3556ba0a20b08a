"""``sphere-patch render``: render a Mitsuba scene to EXR (with metadata) and a tonemapped PNG.

Scenes in ``scenes/`` declare ``$spp``, ``$resx`` and ``$resy`` defaults, which ``--spp`` and
``--resolution`` override. Rendering runs in passes (different seeds, averaged) so that a
progress bar can follow it; the first pass includes Dr.Jit's kernel compilation.
"""

from __future__ import annotations

import os
import re
import time

import numpy as np

from .errors import SpherePatchError


def scene_parameters(path):
    """Names of the ``<default>`` parameters an XML scene declares."""
    try:
        text = open(path, encoding="utf-8").read()
    except OSError as exc:
        raise SpherePatchError(f"{path}: cannot read scene ({exc.strerror})") from exc
    return set(re.findall(r'<default\s+name="([^"]+)"', text))


def load_scene(path, variant="llvm_ad_rgb", spp=None, resolution=None, **params):
    """Load an XML scene with sphere_patch's plugins, overriding declared defaults."""
    import mitsuba as mi

    from . import plugins

    mi.set_variant(variant)
    plugins.register()
    declared = scene_parameters(path)
    kwargs = {k: str(v) for k, v in params.items() if v is not None}
    if spp is not None:
        kwargs["spp"] = str(int(spp))
    if resolution is not None:
        kwargs["resx"], kwargs["resy"] = str(resolution[0]), str(resolution[1])
    missing = sorted(set(kwargs) - declared)
    if missing:
        raise SpherePatchError(f"{path}: the scene declares no <default> for {missing}; "
                               "add e.g. <default name=\"spp\" value=\"64\"/> to override it")
    try:
        # Serially: Mitsuba's parallel loading constructs Python shapes, whose Dr.Jit kernels
        # build the prisms, on worker threads beside the other plugins, which has crashed
        # (seen once in the test suite, a segfault in a worker's kernel launch).
        return mi.load_file(os.fspath(path), parallel=False, **kwargs)
    except Exception as exc:
        raise SpherePatchError(f"{path}: {exc}") from exc


def render_passes(scene, spp, passes, progress=True):
    """Average of ``passes`` renders of ``spp // passes`` samples each (seeds 0, 1, ...).
    Returns (image (H, W, C) float32, seconds, seconds of the first pass)."""
    import mitsuba as mi

    spp_pass = max(1, spp // passes)
    passes = max(1, spp // spp_pass)
    acc = None
    it = range(passes)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="rendering", unit="pass")
    t0 = time.perf_counter()
    first = None
    for k in it:
        img = np.array(mi.render(scene, spp=spp_pass, seed=k), dtype=np.float64)
        if first is None:
            first = time.perf_counter() - t0
        acc = img if acc is None else acc + img
    return (acc / passes).astype(np.float32), time.perf_counter() - t0, first, spp_pass * passes


def write_exr(path, image, metadata):
    """RGB(A) float EXR with string metadata, through the OpenEXR package."""
    import OpenEXR

    image = np.ascontiguousarray(image, dtype=np.float32)
    name = "RGBA" if image.shape[2] == 4 else "RGB"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update({k: str(v) for k, v in metadata.items()})
    with OpenEXR.File(header, {name: image[:, :, :3] if name == "RGB" else image}) as f:
        f.write(os.fspath(path))


def tonemap_png(path, image):
    """sRGB-encoded 8-bit PNG of the linear image (clipped), through pillow."""
    from PIL import Image

    rgb = np.clip(image[:, :, :3], 0.0, None)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1 / 2.4) - 0.055)
    Image.fromarray((np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)).save(path)


def render_file(scene_path, output, spp=None, resolution=None, variant="llvm_ad_rgb",
                passes=8, progress=True, **params):
    scene = load_scene(scene_path, variant, spp, resolution, **params)
    sensor = scene.sensors()[0]
    spp_total = int(spp) if spp is not None else int(sensor.sampler().sample_count())
    image, seconds, first, spp_done = render_passes(scene, spp_total, min(passes, spp_total),
                                                    progress)
    if not np.all(np.isfinite(image)):
        bad = int(np.count_nonzero(~np.isfinite(image).all(axis=2)))
        raise SpherePatchError(f"{scene_path}: {bad} pixels are NaN or Inf")
    h, w = image.shape[:2]
    meta = {"scene": os.path.abspath(scene_path), "spp": spp_done, "render_seconds": f"{seconds:.3f}",
            "variant": variant, "renderer": "sphere-patch spherepatch_path"}
    os.makedirs(os.path.dirname(os.path.abspath(output)) or ".", exist_ok=True)
    write_exr(output, image, meta)
    png = os.path.splitext(output)[0] + ".png"
    tonemap_png(png, image)
    rate = w * h * spp_done / seconds
    print(f"{scene_path}: {w}x{h}, {spp_done} spp in {seconds:.2f} s (first pass, with JIT "
          f"compilation: {first:.2f} s); {rate / 1e6:.3f} M samples/s")
    print(f"wrote {output} and {png}")
    return image


def parse_resolution(text):
    """``"WxH"`` -> ``(W, H)``; None stays None."""
    if not text:
        return None
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise SpherePatchError(f"--resolution must be WxH, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _cmd(args):
    res = parse_resolution(args.resolution)
    render_file(args.scene, args.output, args.spp, res, args.variant, args.passes,
                shading=args.shading, method=args.method)


def register(sub):
    p = sub.add_parser("render", help="render a Mitsuba scene (with spherepatch shapes) to EXR + PNG")
    p.add_argument("scene", help="Mitsuba XML scene")
    p.add_argument("-o", "--output", required=True, help="output .exr (a .png is written beside it)")
    p.add_argument("--spp", type=int, help="samples per pixel (overrides the scene's $spp)")
    p.add_argument("--resolution", help="WxH (overrides the scene's $resx, $resy)")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")
    p.add_argument("--passes", type=int, default=8, help="render passes (progress granularity)")
    p.add_argument("--shading", choices=("true", "vertex"), help="shading normal on spherepatch shapes")
    p.add_argument("--method", help="surface construction of spherepatch shapes (e.g. paper)")
    p.set_defaults(func=_cmd)
