"""The accuracy study and the comparison renders: everything that measures the surface
against other methods and exact references, apart from the renderer.

:mod:`~sphere_patch.study.methods`
    surface evaluators with one interface (flat, Phong, PN, the paper's, smooth), registered
    here, not by the renderer's modules;
:mod:`~sphere_patch.study.references`
    exact surfaces (cylinder, cone, torus, ellipsoid, sphere) and meshes sampled from them;
:mod:`~sphere_patch.study.accuracy`
    ``sphere-patch accuracy``: deviations and observed orders of every method on them;
:mod:`~sphere_patch.study.compare`
    ``sphere-patch compare``: side-by-side renders of a scene or mesh;
:mod:`~sphere_patch.study.figures`
    its numbers (differences against each panel's noise) and figures.

``import sphere_patch`` loads none of this (``tests/test_study.py`` checks it); the
command-line tool and the scripts import what they use.
"""
