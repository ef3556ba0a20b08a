"""``python -m sphere_patch.native [--force]``: build the native shape if it is not current."""
import sys

from . import NativeError, build

try:
    build(force="--force" in sys.argv[1:], quiet=False)
except NativeError as exc:
    print(exc, file=sys.stderr)
    sys.exit(1)
