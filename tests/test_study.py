"""The study (sphere_patch.study) stays apart from the renderer: importing the package and
its rendering modules loads none of it, and the study registers its own evaluators."""

import subprocess
import sys

# Every module the renderer runs through: the package (plugins installed), the kernel, the
# integrator and shape, the scene render and its task runner. Loading any of them must not
# pull in the study; "sphere_patch.study" would then appear in sys.modules.
RENDERER = ("sphere_patch", "sphere_patch.trace.intersect", "sphere_patch.trace.tracer",
            "sphere_patch.mitsuba.integrator", "sphere_patch.mitsuba.shape",
            "sphere_patch.tools.render", "sphere_patch.tools.tasks", "sphere_patch.cli")
PROBE = ("import importlib, sys\n"
         "for name in sys.argv[1:]: importlib.import_module(name)\n"
         "print(sorted(m for m in sys.modules if m.startswith('sphere_patch.study')))\n")


def test_renderer_never_imports_the_study():
    r = subprocess.run([sys.executable, "-c", PROBE, *RENDERER], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_study_registers_every_evaluator():
    r = subprocess.run([sys.executable, "-c", "import sphere_patch.study.methods as m; "
                        "print(m.available())"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "['paper', 'flat', 'phong', 'pn', 'smooth']"
