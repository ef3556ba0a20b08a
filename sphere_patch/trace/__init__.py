"""Ray tracing the smooth surface: the bounding prisms (:mod:`.prisms`, :mod:`.hulls`,
:mod:`.sheets`), their records for the kernel (:mod:`.records`, :mod:`.patchset`), the
intersection kernel (:mod:`.intersect`, with :mod:`.newton`, :mod:`.starts`, :mod:`.guide`),
its NumPy API (:mod:`.tracer`) and the public :class:`~.patchmesh.PatchMesh`. Imports the
mesh and surface layers and the base modules only (docs/layout.md)."""
