"""Deliberate bugs, each run against the tests that should catch it: which survive?

Every mutant is ``(file, exact old text, new text)`` (file: or a tuple of the places that code
has lived, across a refactor) with the tests meant to catch it. For each
one the script copies the repository's files (``git ls-files``: tracked and untracked, not
ignored) to a temporary folder once, runs the mutant's tests there unmutated (the baseline,
once per distinct selection: a mutant is only killed by tests that pass without it), then
replaces the old text by the new (it must occur exactly once in the file, else the mutant is
*not applicable*: the code moved, and nothing is claimed about it), runs ``pytest -x`` on the
selection with a timeout, and restores the file. A mutant whose tests fail is *killed*; one
whose tests pass *SURVIVED*.

The copy is imported in place of the editable install (``PYTHONPATH`` and the working folder
put it first; checked before anything runs). Run from the repository root::

    .venv/bin/python scripts/mutants.py            # all; writes docs/bench/mutants.txt
    .venv/bin/python scripts/mutants.py --list
    .venv/bin/python scripts/mutants.py --only last_bounce --only uv_mirror_v --no-write

Exit status 1 when a mutant survives or a baseline fails.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "docs", "bench", "mutants.txt")


@dataclass(frozen=True)
class Mutant:
    name: str
    file: object       # relative to the repository root; or a tuple of the places the code
                       # has lived (the old text must occur once in all of them together)
    old: str           # exact text, must occur once
    new: str
    tests: tuple       # pytest arguments: files, node ids, -k expressions
    what: str          # the bug, in words


INTEGRATOR = "sphere_patch/mitsuba/integrator.py"
#: where the integrator's surface interaction lives from issue 16 on (the query layer)
INTERACTION = (INTEGRATOR, "sphere_patch/mitsuba/query.py")
#: the intersection kernel, split by idea (docs/layout.md)
INTERSECT = ("sphere_patch/trace/intersect.py", "sphere_patch/trace/newton.py",
             "sphere_patch/trace/starts.py", "sphere_patch/trace/guide.py")
#: the Dr.Jit-route shape, its properties and the scene checks
SHAPE = ("sphere_patch/mitsuba/shape.py", "sphere_patch/mitsuba/shape_props.py",
         "sphere_patch/mitsuba/checks.py")
RENDER = "tests/test_render.py"
CLAIMS = "tests/test_claims.py"
EMITTERS = "tests/test_emitters.py"

MUTANTS = [
    # ---- integrator ---------------------------------------------------------------------
    Mutant("last_bounce", INTEGRATOR,
           "active_next = active & si.is_valid() & (depth + 1 < max_depth)",
           "active_next = active & si.is_valid() & (depth + 2 < max_depth)",
           (f"{RENDER}::test_matches_mitsuba_path_on_the_cornell_box",),
           "the path tracer drops its last bounce"),
    Mutant("mis_emitter_dropped", INTEGRATOR,
           "beta * mis_em * bsdf_val * em_weight",
           "beta * bsdf_val * em_weight",
           (RENDER, "-k", "same_samples_as_path or cornell_box"),
           "emitter sampling without its MIS weight"),
    Mutant("mis_bsdf_dropped", INTEGRATOR,
           "beta * mis * ds.emitter.eval(si, visible)",
           "beta * ds.emitter.eval(si, visible)",
           (RENDER, "-k", "same_samples_as_path or cornell_box"),
           "emitters hit by BSDF sampling without their MIS weight"),
    Mutant("flipped_normal_render", INTERACTION,
           "n = dr.cross(t1, t2)\n",
           "n = dr.cross(t2, t1)\n",
           (RENDER, "-k", "icosphere_renders_as_the_analytic_sphere and diffuse and drjit"),
           "the renderer's surface normal points inwards"),
    Mutant("uv_mirror_v", INTERACTION,
           "b1 * v0 + b2 * v1 + b3 * v2)",
           "1.0 - (b1 * v0 + b2 * v1 + b3 * v2))",
           (f"{RENDER}::test_textures_follow_the_mesh_uvs", "-k", "drjit"),
           "texture coordinate v -> 1 - v"),
    Mutant("uv_swap", INTERACTION,
           "u0, v0, u1, v1, u2, v2 = uv",
           "v0, u0, v1, u1, v2, u2 = uv",
           (f"{RENDER}::test_textures_follow_the_mesh_uvs", "-k", "drjit"),
           "u and v swapped"),
    Mutant("uv_off_by_one", INTERACTION,
           "geo.corner_uv, patch_id * 6 + j, active) for j in range(6)]",
           "geo.corner_uv, patch_id * 6 + (j + 2) % 6, active) for j in range(6)]",
           (f"{RENDER}::test_textures_follow_the_mesh_uvs", "-k", "torus and drjit"),
           "the uv map's corners taken one off (corner k gets corner k+1's uv)"),
    Mutant("vertex_shading_ignored", INTERACTION,
           'if self.shading == "vertex":',
           "if False:",
           (f"{RENDER}::test_vertex_shading_is_the_blended_vertex_normal",),
           'shading="vertex" ignored (the true normal used)'),
    Mutant("hide_emitters_wrong_depth", INTEGRATOR,
           "visible = active & (depth > 0) if self.hide else active",
           "visible = active & (depth > 1) if self.hide else active",
           (RENDER, "-k", "hide_emitters"),
           "hide_emitters also hides emitters seen after one bounce"),
    Mutant("rr_depth_ignored", INTEGRATOR,
           "rr_active = depth >= self.rr_depth",
           "rr_active = depth >= 5",
           (RENDER, "-k", "same_samples_as_path and cornell"),
           "rr_depth ignored (Russian roulette always from depth 5)"),
    Mutant("max_depth_zero_shows_emitters", INTEGRATOR,
           'if dr.hint(self.max_depth == 0, mode="scalar"):',
           'if dr.hint(False, mode="scalar"):',
           (RENDER, "-k", "shallow_max_depth"),
           "at max_depth 0 the emitters in view are shown (path shows nothing, alpha 0)"),
    Mutant("polarized_frames_dropped", INTEGRATOR,
           "bsdf_weight = si.to_world_mueller(bsdf_weight, -bs.wo, si.wi)",
           "pass",
           ("tests/test_polarized.py",),
           "polarized variants: the sampled BSDF's Mueller matrix left in its local frames"),
    # ---- shape -------------------------------------------------------------------------
    Mutant("standin_default_bsdf", SHAPE,
           'self._build_hulls()\n            _record_built(self)\n            inner = mi.Properties()\n'
           '            inner["bsdf"] = self.user_bsdf',
           'self._build_hulls()\n            _record_built(self)\n            inner = mi.Properties()\n'
           '            inner["bsdf"] = mi.load_dict({"type": "diffuse"})',
           (f"{CLAIMS}::test_a_scene_s_shape_carries_the_user_s_bsdf_on_a_triangle_no_ray_meets",),
           "the exact shape's stand-in mesh carries Mitsuba's default BSDF, not the user's"),
    # ---- volpath and aov ---------------------------------------------------------------
    Mutant("volpath_albedo_ignored", "sphere_patch/mitsuba/volpath.py",
           "throughput[not_spectral & act_medium_scatter] *= mueller(mei.sigma_s / mei.sigma_t)",
           "throughput[not_spectral & act_medium_scatter] *= 1.0",
           ("tests/test_volpath.py", "-k", "analytic_sphere"),
           "a scattering event not weighted by the medium's albedo"),
    Mutant("aov_depth_is_distance_squared", "sphere_patch/mitsuba/aov.py",
           "aovs.append(dr.select(hit, si.t, 0.0))",
           "aovs.append(dr.select(hit, si.t * si.t, 0.0))",
           ("tests/test_aov.py", "-k", "analytic_sphere"),
           "the depth AOV computed wrongly"),
    Mutant("aov_mono_channels_from_base_count", "sphere_patch/mitsuba/aov.py",
           "first = c - len(self.names)",
           "first = base + 1",
           ("tests/test_aov.py", "-k", "mono"),
           "our channels read from base_channels_count() (mono: the weight and alpha as depth)"),
    Mutant("to_world_normals_untransposed", SHAPE,
           "n = prep.normals @ np.linalg.inv(M[:3, :3])",
           "n = prep.normals @ M[:3, :3].T",
           (f"{CLAIMS}::test_to_world_with_rotation_and_non_uniform_scale_places_it_as_mitsuba_does",),
           "normals transformed like positions (not by the inverse transpose)"),
    # ---- kernel and walk ---------------------------------------------------------------
    Mutant("walk_wrong_neighbour", INTERSECT,
           "ps.neighbor, candidate * 3 + res.exit_edge, go_across)",
           "ps.neighbor, candidate * 3 + (res.exit_edge + 1) % 3, go_across)",
           ("tests/test_intersect.py::test_watertight_no_pinholes",),
           "the walk jumps to the patch across the wrong edge"),
    Mutant("walk_skips_neighbour", (*INTERSECT, "sphere_patch/trace/patchset.py"),
           "    neighbor[faces[:, 1], local[:, 1]] = faces[:, 0]\n",
           "",
           ("tests/test_intersect.py::test_watertight_no_pinholes",),
           "one side of every interior edge has no neighbour in the walk's table"),
    # (Not listed: the walk not queueing the patch behind a wall it leaves through,
    # `queued = wall & (wall_neighbor == INTERNAL)`. On 10^6 random rays at spot and the
    # icosphere it gives the same hits, faces and crossings as the unmutated walk, t within
    # 7e-14: a safety net for a neighbour's wall that Embree skips where it coincides with
    # the crossed one, whose effect no test here sees. See README, "Tests and mutants".)
    Mutant("newton_stops_early", INTERSECT,
           "CONVERGED = 3.0\n",
           "CONVERGED = 3e5\n",
           ("tests/test_intersect.py::test_sphere_million_rays",),
           "Newton stops once its step is below 3e5 sqrt(eps) (4.5e-3 of the patch)"),
    # ---- area emitters on the smooth surface --------------------------------------------
    Mutant("area_element_flat", "sphere_patch/mitsuba/emission.py",
           "return r, t1, t2, dr.norm(dr.cross(t1, t2))",
           "return r, t1, t2, dr.norm(dr.cross(patch.p[0] - patch.p[2], patch.p[1] - patch.p[2]))",
           (EMITTERS, "-k", "density or lights"),
           "emitter sampling's pdf with the flat triangle's area element, not the patch's"),
    Mutant("emitter_choice_pmf_dropped", "sphere_patch/mitsuba/query.py",
           "per_shape[em.shape] = choice[em.index] if count > 1 else 1.0",
           "per_shape[em.shape] = 1.0",
           (EMITTERS, "-k", "density or lights"),
           "a smooth emitter's pdf without Mitsuba's probability of choosing it"),
    Mutant("shadow_margin_dropped", "sphere_patch/mitsuba/query.py",
           "margin = self._shadow_margin(ray.o, ds, diameter)",
           "margin = mi.Float(0.0)",
           (EMITTERS, "-k", "blocked"),
           "shadow rays to a smooth emitter stop only ShadowEpsilon short of the sample"),
    # ---- construction and mesh preparation ----------------------------------------------
    Mutant("support_curvature_half", "sphere_patch/surface/paper.py",
           'return 2.0 * np.einsum("...k,...k->...", n_i, e)',
           'return 1.0 * np.einsum("...k,...k->...", n_i, e)',
           ("tests/test_surface.py", "-k", "exact_on_spheres"),
           "support sphere of half the curvature"),
    Mutant("flipped_normal_api", "sphere_patch/surface/paper.py",
           "nrm = dr.cross(dr1, dr2)",
           "nrm = dr.cross(dr2, dr1)",
           ("tests/test_surface.py", "-k", "exact_on_spheres"),
           "the surface normal (NumPy API and tables) points inwards"),
    Mutant("gouraud_unweighted", "sphere_patch/mesh/prepare.py",
           "face_normals=fn, face_angles=angles)",
           "face_normals=fn, face_angles=np.ones_like(angles))",
           (f"{CLAIMS}::test_gouraud_normals_are_the_angle_weighted_mean",),
           "Gouraud normals without the angle weights"),
    Mutant("degenerate_kept", "sphere_patch/mesh/prepare.py",
           "valid = twice_area > DEGENERATE_REL_AREA * max(scale2, 1e-300)",
           "valid = twice_area >= 0",
           (f"{CLAIMS}::test_zero_area_faces_are_never_hit",),
           "zero-area faces kept as patches"),
    Mutant("winding_repair_skipped", "sphere_patch/mesh/prepare.py",
           "        if flip.any():\n            faces = faces.copy()",
           "        if False:\n            faces = faces.copy()",
           (f"{CLAIMS}::test_repair_false_skips_duplicate_winding_and_normal_repairs",),
           "inconsistent winding never repaired"),
    Mutant("crease_angle_halved", "sphere_patch/mesh/creases.py",
           "crease = cos < np.cos(np.radians(float(crease_angle)))",
           "crease = cos < np.cos(np.radians(float(crease_angle) / 2))",
           ("tests/test_robustness.py", "-k", "creases_are_crack_free"),
           "crease_angle taken as half the angle given"),
    Mutant("mend_tears_off", "sphere_patch/trace/patchmesh.py",
           'def load(cls, path, normals="file", method="paper", mend_tears=True,',
           'def load(cls, path, normals="file", method="paper", mend_tears=False,',
           ("tests/test_tears.py", "-k", "defaults_mend_it"),
           "PatchMesh.load keeps the paper's torn patches by default"),
    Mutant("mend_creases_not_sharp", "sphere_patch/trace/tears.py",
           "mended = dataclasses.replace(prep, sharp_mode=True)",
           "mended = dataclasses.replace(prep)",
           ("tests/test_tears.py", "-k", "crack_free"),
           "the tear repair's creases are not made sharp edges"),
    Mutant("tear_jumps_unchecked", "sphere_patch/trace/tears.py",
           "return (folding_patches(patch_mesh, only=only) | switching_patches(patch_mesh, only=only)",
           "return (folding_patches(patch_mesh, only=only)",
           ("tests/test_tears.py", "-k", "blow_up or defaults_mend_it or tessellated_mode"),
           "the tear check misses patches whose root jumps"),
]


def copy_repository(dest):
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = os.path.join(ROOT, rel)
        if not os.path.isfile(src):
            continue                      # deleted in the working tree
        os.makedirs(os.path.dirname(os.path.join(dest, rel)), exist_ok=True)
        shutil.copy2(src, os.path.join(dest, rel))


def environment(copy):
    env = dict(os.environ)
    env["PYTHONPATH"] = copy + os.pathsep + env.get("PYTHONPATH", "")
    # The copy holds tracked files only, not the native plugin built from them: it loads the
    # repository's (its build stamp checks that the sources it was built from are the
    # copy's, so a mutant of the C++ sources is refused, not silently run unmutated).
    env.setdefault("SPHERE_PATCH_NATIVE_DIR",
                   os.path.join(ROOT, "sphere_patch", "native", "_build"))
    return env


def run_pytest(copy, tests, timeout):
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    start = time.time()
    try:
        p = subprocess.run(cmd, cwd=copy, env=environment(copy), capture_output=True,
                           text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.time() - start, ""
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", p.stdout, re.M)
    status = "passed" if p.returncode == 0 else ("failed" if p.returncode == 1 else
                                                 f"error (pytest exit {p.returncode})")
    return status, time.time() - start, failed[0] if failed else ""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", action="append", help="run only this mutant (repeatable)")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per pytest run")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--no-write", action="store_true", help=f"do not write {os.path.relpath(OUT, ROOT)}")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    if args.only and len(chosen) != len(set(args.only)):
        known = {m.name for m in MUTANTS}
        ap.error(f"unknown mutant(s): {sorted(set(args.only) - known)}")
    if args.list:
        for m in chosen:
            where = m.file if isinstance(m.file, str) else " or ".join(m.file)
            print(f"{m.name:32s} {where:28s} {m.what}")
        return 0
    lines = []
    def say(text):
        print(text, flush=True)
        lines.append(text)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    say(f"# scripts/mutants.py at {commit}{' (with uncommitted changes)' if dirty else ''}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, timeout {args.timeout:.0f} s")
    with tempfile.TemporaryDirectory(prefix="sphere-patch-mutants-") as copy:
        copy_repository(copy)
        where = subprocess.run([sys.executable, "-c", "import sphere_patch; print(sphere_patch.__file__)"],
                               cwd=copy, env=environment(copy), capture_output=True, text=True)
        if not where.stdout.strip().startswith(copy):
            raise SystemExit(f"mutants.py: the copy's sphere_patch is not the one imported "
                             f"({where.stdout.strip() or where.stderr.strip()}); refusing to run")
        baseline = {}
        results = []
        for m in chosen:
            homes = (m.file,) if isinstance(m.file, str) else m.file
            texts = {rel: open(os.path.join(copy, rel), encoding="utf-8").read()
                     for rel in homes if os.path.exists(os.path.join(copy, rel))}
            count = sum(t.count(m.old) for t in texts.values())
            if count != 1:
                why = ("file missing" if not texts else
                       f"old text occurs {count} times in {', '.join(texts)}")
                results.append((m, "not applicable", 0.0, why))
                say(f"{m.name:32s} not applicable ({why})")
                continue
            rel = next(r for r, t in texts.items() if m.old in t)
            path, text = os.path.join(copy, rel), texts[rel]
            if m.tests not in baseline:
                baseline[m.tests] = run_pytest(copy, m.tests, args.timeout)
            base = baseline[m.tests]
            if base[0] != "passed":
                results.append((m, "baseline fails", base[1], base[2] or base[0]))
                say(f"{m.name:32s} baseline fails: {base[2] or base[0]} (unmutated tests)")
                continue
            try:
                with open(path, "w", encoding="utf-8") as f:
                    f.write(text.replace(m.old, m.new))
                status, seconds, first = run_pytest(copy, m.tests, args.timeout)
            finally:
                with open(path, "w", encoding="utf-8") as f:
                    f.write(text)
            verdict = {"passed": "SURVIVED", "timeout": "killed (timeout)"}.get(status, "killed")
            results.append((m, verdict, seconds, first))
            say(f"{m.name:32s} {verdict:16s} {seconds:6.1f} s  {first or status}")
    survived = [r for r in results if r[1] == "SURVIVED"]
    broken = [r for r in results if r[1] == "baseline fails"]
    na = [r for r in results if r[1] == "not applicable"]
    say(f"# {len(results)} mutants: {sum(r[1].startswith('killed') for r in results)} killed, "
        f"{len(survived)} survived, {len(na)} not applicable, {len(broken)} with failing baselines")
    for m, verdict, _, _ in results:
        if verdict != "killed":
            say(f"#   {m.name}: {verdict} - {m.what} ({m.file if isinstance(m.file, str) else ' or '.join(m.file)})")
    if not args.no_write and not args.only:
        with open(OUT, "w", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
    return 1 if survived or broken else 0


if __name__ == "__main__":
    sys.exit(main())
