"""The ``smooth`` evaluation (sphere_patch.surface.smooth.smooth_jet) gives the surface of the formula
as first written (tests/smooth_reference.py; the evaluation was reorganised for speed): same
points, tangents and normals to float64 rounding, on random points, edges and corners, with
and without creases."""

import numpy as np
import pytest
import drjit as dr

import sphere_patch as sp
from sphere_patch.mesh import creases
from sphere_patch.surface import smooth
from sphere_patch.surface.paper import array_types

from conftest import mesh_path
from smooth_reference import ReferenceTable

Float = dr.llvm.Float64
_, _, UInt32, _ = array_types(Float)

#: Largest difference allowed, relative to the mesh's bounding-box diagonal (points) or to the
#: tangent's own length (tangents; normals are unit). Both evaluations compute the same
#: algebra in float64 in another order (the corner's part of Q shared by two edge ends, one
#: reciprocal per corner instead of divisions), so they differ by rounding carried through
#: two Newton steps on t: measured at most 5e-17 of the diagonal on the points and 8e-16 on
#: tangents and normals (spot, torus, fandisk). Allowed 1e-12 (4500 eps, 1000x the largest)
#: for other CPUs' FMA contraction. A rank-1 term dropped moves points by 9e-5 (fandisk) to
#: 9e-3 (torus) of the diagonal; an expansion of the vertex forms in (1, b1, b2) that cancels
#: near the corners missed by 0.06 relative on spot's corner tangents.
REL = 1e-12


def samples(face_count, rng, count=4000):
    """Faces and barycentrics: interior points, points on each edge, and the corners."""
    interior = rng.dirichlet([1.0, 1.0, 1.0], count)
    s = rng.random(count)
    edge = np.stack([s, 1.0 - s, np.zeros(count)], axis=1)
    edge = np.concatenate([np.roll(edge, k, axis=1) for k in range(3)])
    corner = np.repeat(np.eye(3), count // 10, axis=0)
    bary = np.concatenate([interior, edge, corner])
    return rng.integers(0, face_count, len(bary)), bary


def jets(table, reference, face, bary, derivatives):
    f = UInt32(face.astype(np.uint32))
    b1, b2 = Float(bary[:, 0]), Float(bary[:, 1])
    patch, reference = table.fetch(f), reference.fetch(f)
    if isinstance(patch, creases.SharpPatch):
        ref = creases.SharpPatch(reference, table.sharp.fetch(f))
    else:
        ref = reference
    out = []
    for p in (patch, ref):
        r, t1, t2 = p.jet(b1, b2, derivatives)
        out.append([np.array(x).T for x in ((r, t1, t2) if derivatives else (r,))])
    return out


def unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("name, crease", [("spot.obj", None), ("torus.ply", None),
                                          ("fandisk.obj", 30)])
def test_evaluation_is_the_reference_formula(name, crease):
    m = sp.PatchMesh.load(mesh_path(name), method="smooth",
                          **({} if crease is None else {"crease_angle": crease}))
    assert (m.sharp is not None) == (crease is not None)
    prep = m.prepared
    constants = smooth.smooth_constants(prep.vertices, prep.faces, prep.normals, prep.valid)
    face, bary = samples(m.face_count, np.random.default_rng(7))
    table = m.dr_table(Float)
    diag = np.linalg.norm(np.ptp(prep.vertices, axis=0))
    (r, t1, t2), (R, T1, T2) = jets(table, ReferenceTable(constants, Float), face, bary,
                                    True)
    assert np.abs(r - R).max() <= REL * diag
    for a, b in ((t1, T1), (t2, T2)):
        assert np.all(np.linalg.norm(a - b, axis=1) <= REL * np.linalg.norm(b, axis=1))
    nn, NN = unit(np.cross(t1, t2)), unit(np.cross(T1, T2))
    assert np.linalg.norm(nn - NN, axis=1).max() <= REL
    # the point-only path takes the same root
    (r0,), (R0,) = jets(table, ReferenceTable(constants, Float), face, bary, False)
    assert np.abs(r0 - R0).max() <= REL * diag
    assert np.abs(r0 - r).max() <= REL * diag
