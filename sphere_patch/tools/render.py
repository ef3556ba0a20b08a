"""``sphere-patch render``: render a Mitsuba scene to EXR (with metadata) and a tonemapped PNG.

``--spp`` and ``--resolution`` override the scene's sampler and film, declared as ``$spp``,
``$resx``, ``$resy`` defaults or not (:func:`load_scene`). Rendering runs in passes (seeds ``seed + k``), which a progress bar
follows, which run as tasks in this process or on a Dask cluster (:mod:`sphere_patch.tools.tasks`),
which are saved as they finish so that an interrupted run resumes (:class:`PassStore`), and
whose images are merged exactly, in pass order (:class:`PassSum`); the first pass includes
Dr.Jit's kernel compilation.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time

import numpy as np

from ..errors import SpherePatchError
from ..mitsuba import plugins
from .tasks import (Progress, add_options, cached, check_count, open_runner, runner_from_args,
                    ship as ship_files, unpack)


def scene_parameters(path):
    """Names of the ``<default>`` parameters an XML scene declares."""
    try:
        text = open(path, encoding="utf-8").read()
    except OSError as exc:
        raise SpherePatchError(f"{path}: cannot read scene ({exc.strerror})") from exc
    return set(re.findall(r'<default\s+name="([^"]+)"', text))


def set_variant(variant):
    """``mi.set_variant``, failing with a message that names the variant and what to do (a
    CUDA variant on a machine without a CUDA device fails inside Dr.Jit otherwise)."""
    import mitsuba as mi

    if variant not in mi.variants():
        raise SpherePatchError(f"unknown Mitsuba variant {variant!r}; this Mitsuba has "
                               f"{', '.join(mi.variants())}")
    try:
        mi.set_variant(variant)
    except (ImportError, RuntimeError) as exc:
        backend = "a CUDA device and driver" if variant.startswith("cuda") else "its backend"
        raise SpherePatchError(f"Mitsuba variant {variant!r} cannot be used here: it needs "
                               f"{backend} ({str(exc).splitlines()[0]}); llvm_ad_rgb runs on "
                               "the CPU") from exc


def load_scene(path, variant="llvm_ad_rgb", spp=None, resolution=None, **params):
    """Load an XML scene with sphere_patch's plugins, overriding declared defaults.

    ``spp`` and ``resolution`` override the scene's sensor whether or not the scene declares
    ``$spp``/``$resx``/``$resy``: a declared default is overridden at parse time; otherwise the
    loaded films get the resolution through ``mi.traverse`` (:func:`set_resolution`), and the
    samples per pixel are what every pass asks ``mi.render`` for (:func:`render_pass`), which
    takes precedence over the sampler's count. Other ``params`` must be declared defaults."""
    import mitsuba as mi

    set_variant(variant)
    plugins.register()
    declared = scene_parameters(path)
    kwargs = {k: str(v) for k, v in params.items() if v is not None}
    missing = sorted(set(kwargs) - declared)
    if missing:
        raise SpherePatchError(f"{path}: the scene declares no <default> for {missing}; "
                               "add e.g. <default name=\"shading\" value=\"true\"/> to "
                               "override it")
    if spp is not None and "spp" in declared:
        kwargs["spp"] = str(int(spp))
    by_default = resolution is not None and {"resx", "resy"} <= declared
    if by_default:
        kwargs["resx"], kwargs["resy"] = str(resolution[0]), str(resolution[1])
    try:
        # Serially: Mitsuba's parallel loading constructs Python shapes, whose Dr.Jit kernels
        # build the prisms, on worker threads beside the other plugins, which has crashed
        # (seen once in the test suite, a segfault in a worker's kernel launch).
        scene = mi.load_file(os.fspath(path), parallel=False, **kwargs)
    except Exception as exc:
        raise SpherePatchError(f"{path}: {exc}") from exc
    if resolution is not None and not by_default:
        set_resolution(scene, resolution, path)
    return scene


def set_resolution(scene, resolution, where):
    """Give every film of the loaded ``scene`` the size ``resolution`` (W, H), through
    ``mi.traverse`` (its sensors then recompute their aspect ratio). This works on whatever
    the parser built (references, includes, any film plugin with a ``size``), where editing
    the XML text would have to follow them. A film with a crop window is refused: which
    part of the new size it should crop is not clear."""
    import mitsuba as mi

    params = mi.traverse(scene)
    films = [k[:-len(".size")] for k in params.keys() if k.endswith("film.size")]
    if not films:
        raise SpherePatchError(f"{where}: --resolution: the scene has no film with a size")
    for film in films:
        size = list(params[film + ".size"])
        crop = list(params[film + ".crop_size"]) if film + ".crop_size" in params else size
        if crop != size:
            raise SpherePatchError(f"{where}: --resolution: the film {film!r} has a crop "
                                   f"window ({crop[0]}x{crop[1]} of {size[0]}x{size[1]}); "
                                   "remove the crop or set the size in the scene")
        params[film + ".size"] = [int(resolution[0]), int(resolution[1])]
        params[film + ".crop_size"] = [int(resolution[0]), int(resolution[1])]
    params.update()


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Everything that says how a scene is loaded, so that every process loads it the same
    way: picklable (it travels with each task) and hashable (the key of the per-process
    scene cache, :func:`sphere_patch.tools.tasks.cached`)."""

    path: str                       # absolute, as the workers must read it
    variant: str = "llvm_ad_rgb"
    spp: int | None = None
    resolution: tuple | None = None
    params: tuple = ()              # sorted (name, value) pairs of scene parameters

    @classmethod
    def of(cls, path, variant="llvm_ad_rgb", spp=None, resolution=None, **params):
        """The spec of :func:`load_scene`'s arguments (None-valued parameters dropped)."""
        return cls(os.path.abspath(path), variant, None if spp is None else int(spp),
                   None if resolution is None else tuple(int(x) for x in resolution),
                   tuple(sorted((k, str(v)) for k, v in params.items() if v is not None)))

    def load(self, shipped=None):
        """The loaded scene, once per process; from this process's copy of ``shipped``
        (:func:`sphere_patch.tools.tasks.ship`) when given."""
        if shipped is not None:
            return dataclasses.replace(self, path=unpack(shipped)).load()
        return cached(("scene", self), lambda: load_scene(
            self.path, self.variant, self.spp, self.resolution, **dict(self.params)))


@dataclasses.dataclass(frozen=True)
class PassPlan:
    """``passes`` passes of ``spp_pass`` samples each; pass k uses seed ``seed + k``."""

    spp_pass: int
    passes: int
    seed: int = 0

    @classmethod
    def of(cls, spp, passes, seed=0):
        """About ``spp`` samples in ``passes`` passes: ``spp // passes`` each (at least 1),
        as many passes of that as fit in ``spp``."""
        spp_pass = max(1, int(spp) // int(passes))
        return cls(spp_pass, max(1, int(spp) // spp_pass), int(seed))

    @property
    def spp(self):
        return self.spp_pass * self.passes


def render_pass(scene, spp, seed):
    """One pass: Mitsuba's image of ``spp`` samples per pixel with ``seed``, float32
    (H, W, C). The film divides by its filter weights, so the image is the pass's mean;
    a pass's partial sum is this image with weight ``spp``."""
    import mitsuba as mi

    return np.array(mi.render(scene, spp=int(spp), seed=int(seed)), dtype=np.float32)


def pass_task(spec, spp, seed, shipped=None):
    """Task: one pass of the scene ``spec`` (read from ``shipped`` when given) -> (image,
    seconds, including the scene load of a process's first task)."""
    t0 = time.perf_counter()
    image = render_pass(spec.load(shipped), spp, seed)
    return image, time.perf_counter() - t0


def scene_spp_task(spec, shipped=None):
    """Task: the samples per pixel the scene's sampler asks for."""
    return int(spec.load(shipped).sensors()[0].sampler().sample_count())


def scene_channels_task(spec, shipped=None):
    """Task: what names the channels of the scene's image (:func:`image_channels`): whether
    the variant is monochromatic, whether the film has alpha, the integrator's AOV names."""
    import mitsuba as mi

    scene = spec.load(shipped)
    film = scene.sensors()[0].film()
    alpha = bool(mi.has_flag(film.flags(), mi.FilmFlags.Alpha))
    return mi.is_monochromatic, alpha, list(scene.integrator().aov_names())


def image_channels(mono, alpha, aov_names, count):
    """Names of the ``count`` channels of the image that ``mi.render`` returns.

    A plain integrator's image is the film's base channels, ``Y`` (mono variants, which drop
    alpha) or ``R, G, B`` [``A``], then its AOVs. An ``aov`` integrator's (Mitsuba's, or
    ``spherepatch_aov``) is, per nested integrator ``X``, as many of ``X.R, X.G, X.B, X.A``
    as the film has base channels (``X.Y`` in mono), then the AOV types. The two layouts
    never have the same length, so ``count`` tells them apart; None if neither fits."""
    base = ["Y"] if mono else ["R", "G", "B"] + (["A"] if alpha else [])
    plain = base + list(aov_names)
    if len(plain) == count:
        return plain
    nested = [n[:-2] for n in aov_names if n.endswith(".A")
              and all(f"{n[:-2]}.{c}" in aov_names for c in "RGB")]
    kept = []
    for n in aov_names:
        x, _, c = n.rpartition(".")
        if x in nested and c in "RGBA":
            if "RGBA".index(c) < len(base):
                kept.append(f"{x}.Y" if mono else n)
        else:
            kept.append(n)
    return kept if len(kept) == count else None


class PassSum:
    """The exact merge of ``passes`` equal-weight passes: the float64 sum of their images
    taken in pass order, whatever order they arrive in (a pass that arrives early waits
    until those before it are in), divided by their number and rounded to float32 once.
    Every way of running the passes (one process, tasks on any number of workers, resumed
    from saved passes) therefore gives the same bits as long as the passes are the same."""

    def __init__(self, passes):
        self.passes = int(passes)
        self.sum = None
        self._next = 0
        self._waiting = {}

    def add(self, k, image):
        """Pass ``k``'s image (float32 (H, W, C))."""
        if not 0 <= k < self.passes or k < self._next or k in self._waiting:
            raise ValueError(f"pass {k} is out of range or merged twice")
        if self.sum is not None and image.shape != self.sum.shape:
            raise SpherePatchError(f"pass {k} has shape {image.shape}, the others "
                                   f"{self.sum.shape}")
        self._waiting[k] = image
        while self._next in self._waiting:
            img = np.asarray(self._waiting.pop(self._next), dtype=np.float64)
            self.sum = img if self.sum is None else self.sum + img
            self._next += 1

    @property
    def count(self):
        """Passes added so far."""
        return self._next + len(self._waiting)

    def mean(self):
        """The merged image, float32; every pass must be in."""
        if self._next != self.passes:
            raise ValueError(f"{self.passes - self.count} of {self.passes} passes missing")
        return (self.sum / self.passes).astype(np.float32)


def merge(images):
    """The :class:`PassSum` mean of a sequence of pass images, in their order."""
    total = PassSum(len(images))
    for k, image in enumerate(images):
        total.add(k, image)
    return total.mean()


class PassStore:
    """Finished passes saved next to the output, so that an interrupted run resumes from
    them: the folder ``OUT.passes/`` holds ``state.json`` (which render the passes belong
    to, :func:`render_state`) and ``pass_00007.npy`` (pass 7's float32 image, bit for bit),
    each file written whole or not at all (a temporary name, then a rename)."""

    def __init__(self, output, state):
        self.dir = os.fspath(output) + ".passes"
        self.state = state

    def _pass_path(self, k):
        return os.path.join(self.dir, f"pass_{k:05d}.npy")

    def _saved_state(self):
        """The state the folder was written for; None when there is no folder."""
        if not os.path.isdir(self.dir):
            if os.path.exists(self.dir):
                raise SpherePatchError(f"{self.dir} exists and is not a folder of saved passes")
            return None
        try:
            with open(os.path.join(self.dir, "state.json"), encoding="utf-8") as f:
                return json.load(f)
        except (OSError, ValueError) as exc:
            raise SpherePatchError(f"{self.dir} exists but has no readable state.json, so it "
                                   "is not sphere-patch's saved passes; move it away") from exc

    def open(self, fresh=False, say=print):
        """The passes saved for this render, {k: image}; starts a new folder when there is
        none, when it was written for another render (``say`` tells which setting differs)
        or when ``fresh``."""
        saved = self._saved_state()
        found = {}
        if saved is not None and not fresh and saved != self.state:
            diff = [f"{k}: {saved.get(k)!r} then, {v!r} now" for k, v in self.state.items()
                    if saved.get(k) != v]
            say(f"{self.dir}: the saved passes are for another render ({'; '.join(diff)}); "
                "starting fresh")
        elif saved is not None and not fresh:
            for k in range(self.state["passes"]):
                try:
                    found[k] = np.load(self._pass_path(k))
                except (OSError, ValueError):     # not rendered yet
                    continue
        if saved is not None and not found:
            self.remove()
        if not os.path.isdir(self.dir):
            os.makedirs(self.dir)
            self._write(os.path.join(self.dir, "state.json"),
                        lambda f: f.write(json.dumps(self.state, indent=1).encode()))
        return found

    def save(self, k, image):
        """Save pass ``k``."""
        self._write(self._pass_path(k), lambda f: np.save(f, np.asarray(image, np.float32)))

    @staticmethod
    def _write(path, write):
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)

    def remove(self):
        """Delete the folder's own files and the folder (nothing else in it is touched)."""
        for name in os.listdir(self.dir):
            if name == "state.json" or re.fullmatch(r"pass_\d{5}\.npy(\.tmp)?", name):
                os.remove(os.path.join(self.dir, name))
        os.rmdir(self.dir)


def file_sha256(path):
    """SHA-256 of a file's bytes."""
    import hashlib

    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def render_state(spec, plan):
    """What the saved passes of a render must match to be resumed: the scene (path and the
    SHA-256 of its file, which holds its default resolution and samples), the variant, the
    overrides (resolution, parameters) and the plan (samples per pass, passes, first seed).
    The files the scene names (meshes, textures) are not hashed."""
    try:
        digest = file_sha256(spec.path)
    except OSError as exc:
        raise SpherePatchError(f"{spec.path}: cannot read scene ({exc.strerror})") from exc
    return {"scene": spec.path, "scene_sha256": digest, "variant": spec.variant,
            "resolution": list(spec.resolution) if spec.resolution else None,
            "params": dict(spec.params), "spp_pass": plan.spp_pass, "passes": plan.passes,
            "seed": plan.seed}


def render_passes(runner, spec, plan, store=None, fresh=False, progress=True, on_pass=None,
                  shipped=None):
    """Render the passes of ``plan`` on ``runner`` (:mod:`sphere_patch.tools.tasks`; the scene
    read from ``shipped`` when given) and merge them exactly (:class:`PassSum`). With a :class:`PassStore`, passes saved by an earlier
    run are read instead of rendered, and each new pass is saved as it arrives.
    ``on_pass(k)`` runs after pass k is merged and saved.

    Returns (image float32 (H, W, C), seconds of this run's passes, seconds of its first
    task (scene load on a worker and kernel compilation included), passes rendered now)."""
    found = store.open(fresh) if store is not None else {}
    total = PassSum(plan.passes)
    for k, image in sorted(found.items()):
        total.add(k, image)
    if found:
        print(f"{store.dir}: resuming from {len(found)} saved passes of {plan.passes}")
    bar = Progress(plan.passes, len(found), enabled=progress)
    todo = [k for k in range(plan.passes) if k not in found]
    t0 = time.perf_counter()
    first = None
    try:
        calls = [(spec, plan.spp_pass, plan.seed + k, shipped) for k in todo]
        for i, (image, seconds) in runner.run(pass_task, calls):
            k = todo[i]
            if store is not None:
                store.save(k, image)
            total.add(k, image)
            first = seconds if first is None else first
            bar.advance(1, image.shape[0] * image.shape[1] * plan.spp_pass)
            if on_pass is not None:
                on_pass(k)
    except KeyboardInterrupt:
        if store is not None:
            bar.write(f"interrupted: {total.count} of {plan.passes} passes are saved in "
                      f"{store.dir}; the same command resumes from them")
        raise
    finally:
        bar.close()
    return total.mean(), time.perf_counter() - t0, first or 0.0, len(todo)


def write_exr(path, image, metadata, channels=None):
    """Float EXR with string metadata, through the OpenEXR package: every channel of
    ``image`` under its name in ``channels`` (default R, G, B[, A]: 3 or 4 channels)."""
    import OpenEXR

    image = np.ascontiguousarray(image, dtype=np.float32)
    if channels is None:
        channels = ["R", "G", "B", "A"][:image.shape[2]]
    if len(channels) != image.shape[2]:
        raise SpherePatchError(f"{path}: {image.shape[2]} image channels for the "
                               f"{len(channels)} names {channels}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update({k: str(v) for k, v in metadata.items()})
    layers = {name: np.ascontiguousarray(image[:, :, k]) for k, name in enumerate(channels)}
    with OpenEXR.File(header, layers) as f:
        f.write(os.fspath(path))


def display_channels(image, names):
    """The channels of ``image`` a PNG shows: R, G, B (or the nested image's ``X.R, X.G, X.B``,
    or one grey ``Y``/``X.Y``) where there are such, else the first (or first three)."""
    for k in range(len(names)):
        x, _, c = names[k].rpartition(".")
        if c == "R" and names[k + 1:k + 3] == [f"{x}.G" if x else "G", f"{x}.B" if x else "B"]:
            return image[..., k:k + 3]
        if c == "Y" and f"{x}.X" not in names:
            return image[..., k:k + 1]
    return image[..., :3] if image.shape[-1] >= 3 else image[..., :1]


def srgb8(image):
    """8-bit sRGB encoding (IEC 61966-2-1) of the linear RGB of ``image`` (..., >= 3), or of
    its one grey channel (..., 1), clipped to [0, 1]."""
    rgb = np.clip(image[..., :1] if image.shape[-1] == 1 else image[..., :3], 0.0, None)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def tonemap_png(path, image):
    """sRGB-encoded 8-bit PNG of the linear image (clipped), through pillow."""
    from PIL import Image

    encoded = srgb8(image)
    Image.fromarray(encoded[..., 0] if encoded.shape[-1] == 1 else encoded).save(path)


def render_file(scene_path, output, spp=None, resolution=None, variant="llvm_ad_rgb",
                passes=8, progress=True, runner=None, seed=0, fresh=False, on_pass=None,
                ship=False, **params):
    """Render an XML scene to ``output`` (EXR with metadata) and a PNG beside it, in
    ``passes`` passes (seeds ``seed``, ``seed + 1``, ...) on ``runner`` (default: this
    process), resuming from the passes saved in ``output + ".passes/"`` by an interrupted
    run of the same render unless ``fresh``; the folder is removed once the EXR is written.
    ``ship``: send the scene's files with the tasks (:func:`sphere_patch.tools.tasks.ship`).
    Returns the image."""
    check_count("--spp", spp)
    check_count("--passes", passes)
    if runner is None:
        with open_runner() as runner:
            return render_file(scene_path, output, spp, resolution, variant, passes, progress,
                               runner, seed, fresh, on_pass, ship, **params)
    spec = SceneSpec.of(scene_path, variant, spp, resolution, **params)
    shipped = runner.share(ship_files(spec.path)) if ship else None
    if runner.in_process:
        spec.load(shipped)   # before the clock starts: the passes' time is the render's
    spp_total = int(spp) if spp is not None else runner.call(scene_spp_task, spec, shipped)
    channels = runner.call(scene_channels_task, spec, shipped)
    plan = PassPlan.of(spp_total, min(passes, spp_total), seed)
    store = PassStore(output, render_state(spec, plan))
    image, seconds, first, rendered = render_passes(runner, spec, plan, store, fresh, progress,
                                                    on_pass, shipped)
    if not np.all(np.isfinite(image)):
        bad = int(np.count_nonzero(~np.isfinite(image).all(axis=2)))
        raise SpherePatchError(f"{scene_path}: {bad} pixels are NaN or Inf")
    h, w = image.shape[:2]
    meta = {"scene": spec.path, "spp": plan.spp, "render_seconds": f"{seconds:.3f}",
            "variant": variant, "seed": plan.seed, "passes": plan.passes,
            "renderer": "sphere-patch spherepatch_path"}
    os.makedirs(os.path.dirname(os.path.abspath(output)) or ".", exist_ok=True)
    names = image_channels(*channels, image.shape[2])
    if names is None:
        names = [f"C{k}" for k in range(image.shape[2])]
        print(f"warning: {scene_path}: channels of the integrator's image not recognised; "
              f"written as {names[0]}..{names[-1]}")
    write_exr(output, image, meta, names)
    png = os.path.splitext(output)[0] + ".png"
    tonemap_png(png, display_channels(image, names))
    store.remove()
    if rendered:
        rate = w * h * plan.spp_pass * rendered / seconds
        print(f"{scene_path}: {w}x{h}, {plan.spp} spp ({rendered} of {plan.passes} passes "
              f"rendered now) in {seconds:.2f} s (first pass, with JIT compilation: "
              f"{first:.2f} s); {rate / 1e6:.3f} M samples/s")
    else:
        print(f"{scene_path}: {w}x{h}, {plan.spp} spp, every pass read from the saved ones")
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
    with runner_from_args(args) as runner:
        render_file(args.scene, args.output, args.spp, res, args.variant, args.passes,
                    runner=runner, seed=args.seed, fresh=args.fresh, ship=args.ship,
                    shading=args.shading, method=args.method)


def register(sub):
    p = sub.add_parser("render", help="render a Mitsuba scene (with spherepatch shapes) to EXR + PNG")
    p.add_argument("scene", help="Mitsuba XML scene")
    p.add_argument("-o", "--output", required=True, help="output .exr (a .png is written beside it)")
    p.add_argument("--spp", type=int, help="samples per pixel (overrides the scene's $spp)")
    p.add_argument("--resolution", help="WxH (overrides the scene's $resx, $resy)")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")
    p.add_argument("--passes", type=int, default=8,
                   help="render passes (default 8): the units of progress, of the tasks on a "
                        "cluster and of resuming")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the first pass; pass k uses SEED + k (default 0)")
    p.add_argument("--fresh", action="store_true",
                   help="ignore the passes an interrupted run saved in OUTPUT.passes/")
    p.add_argument("--shading", choices=("true", "vertex"), help="shading normal on spherepatch shapes")
    p.add_argument("--method", help="surface construction of spherepatch shapes (e.g. paper)")
    add_options(p)
    p.set_defaults(func=_cmd)
