"""The surface's mathematics, the layer just above the base modules: the paper's construction
(:mod:`.paper`), its tangent-continuous variant (:mod:`.smooth`) and the geometry of triangles
and barycentric grids they share (:mod:`.geometry`). Imports nothing of sphere_patch but
:mod:`sphere_patch.errors`, ``_llvm`` and ``cache`` (docs/layout.md)."""
