"""``python -m sphere_patch``: the ``sphere-patch`` command line (:mod:`sphere_patch.cli`)."""

import sys

from .cli import main

sys.exit(main())
