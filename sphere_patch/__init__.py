"""sphere_patch: the spherical-interpolation surface of Gusyatin & Gusyatin (2013) for
triangle meshes, evaluated and ray traced with Dr.Jit, rendered through Mitsuba 3.

Importing the package first points Dr.Jit's LLVM backend at a libLLVM that works with
Dr.Jit 1.5 (see :mod:`sphere_patch._llvm`), so import it before using Dr.Jit or Mitsuba.
"""

from .errors import LLVMNotFoundError, MeshError, SpherePatchError
from . import _llvm

LLVM_PATH = _llvm.configure()

from .mesh.prepare import MeshWarning, PreparedMesh  # noqa: E402
from .trace.patchmesh import PatchMesh  # noqa: E402
from .surface import smooth  # noqa: E402,F401  (registers method="smooth")
from .mitsuba import plugins as _plugins  # noqa: E402

_plugins.install()   # the Mitsuba plugins, for the variant set now and every one set later

__version__ = "0.1.0"
register = _plugins.register
__all__ = ["register", "PatchMesh", "PreparedMesh", "MeshError", "MeshWarning", "SpherePatchError",
           "LLVMNotFoundError", "LLVM_PATH"]
