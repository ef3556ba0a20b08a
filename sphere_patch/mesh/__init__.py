"""Meshes in and out: reading, validating, welding and repairing a triangle mesh
(:mod:`.prepare`), its combinatorics (:mod:`.topology`), sharp creases (:mod:`.creases`) and
the tessellation of the smooth surface back into triangles (:mod:`.tessellate`). Imports the
surface layer and the base modules only (docs/layout.md)."""
