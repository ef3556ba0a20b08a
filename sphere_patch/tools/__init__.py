"""The renderer's tools: rendering scenes in passes (:mod:`.render`), tasks run here or on a
Dask cluster (:mod:`.tasks`, :mod:`.cluster`, :mod:`.threads`) and the probes that measure
the kernel against the exact trace (:mod:`.probes`). The command line is
:mod:`sphere_patch.cli`. Imports the layers below only (docs/layout.md)."""
