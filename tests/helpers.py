"""Sampling and image-comparison helpers shared by the tests."""

import numpy as np

from sphere_patch.mesh.topology import interior_edges, position_ids, position_interior_edges

#: The float64 API may miss only rays that are tangent to the surface at their target. A ray
#: meeting a surface of curvature radius R at |cos| = c dips c^2 R / 2 below it, and Newton
#: takes a point within 0.01 sqrt(eps) ~ 1.5e-10 patch diameters of the ray for a root
#: (intersect.newton_patch): a dip smaller than that may be taken for a near miss, which for
#: R = the patch diameter means c < sqrt(3e-10) = 1.7e-5. Allowed: below 1e-4 (R down to
#: 1/36 of the patch). On the CPU a count of such rays is no bound (Embree's float32
#: traversal differs between CPUs); this is.
TANGENT_COS = 1e-4


#: Relative radial error of r_s on an icosphere with exact normals (both constructions are
#: exact on spheres, so only float64 rounding remains). Measured: 1 to 2 eps (2.2e-16) at
#: radius 1 and 1e3 and at subdivisions 2-3, and 105 eps on the 80-face icosphere of radius
#: 1e-3 (paper and smooth alike). Allowed: 1e-12 (4500 eps, 40x the worst, for other CPUs'
#: FMA contraction); a construction that is not exact errs by 1e-4 or more on these meshes
#: (PN and Phong: 3e-3 of M on the 80-face icosphere).
SPHERE_REL = 1e-12

#: 1 - cos between the surface normal and the radial direction on such a sphere: the dot
#: product of two unit vectors rounded to float64 (each normalised to within 1 eps, the dot
#: product to 3 more). Measured 2 eps; allowed 16 eps (an angle of 3 sqrt(eps) = 4e-8 rad).
SPHERE_COS = 16 * np.finfo(np.float64).eps


def acceptance(m, face, o, point, dtype=np.float64):
    """How far from its ray newton_patch may take a root to be (in ``dtype``): 0.01 sqrt(eps)
    of the patch's diameter (its acceptance tolerance) plus 16 eps of the largest coordinate."""
    eps = float(np.finfo(dtype).eps)
    diameter = np.array(m.tracer().patchset.diameter)[face]
    scale = np.maximum(np.abs(point).max(axis=1), np.abs(o).max(axis=1))
    return 0.01 * np.sqrt(eps) * diameter + 16 * eps * scale


def central_difference_tolerance(m, step):
    """Bound on |central difference - analytic tangent| for evaluate() with barycentric step
    ``step``: each evaluation rounds r_s to within about 4 eps |r| (float64), so the
    difference quotient errs by up to 4 eps max|r| / step; allowed twice that (measured: 0.2
    of it on spot, 0.4 on fandisk). The truncation error, step^2 / 6 times the third
    derivative, is below 1e-12 of the patch here and neglected."""
    return 8 * np.finfo(np.float64).eps * np.abs(m.vertices).max() / step


def vertex_samples(face_count):
    """(face_ids, bary) for the three corners of every face."""
    return np.repeat(np.arange(face_count), 3), np.tile(np.eye(3), (face_count, 1))


def edge_pairs(m, steps=9):
    """Points along every interior edge, as seen from both of its faces.

    Returns (f0, b0, f1, b1): the same surface points parameterised on face 0 and face 1."""
    edge, faces, local = interior_edges(m.faces, m.valid)
    t = np.linspace(0.0, 1.0, steps)
    E = len(edge)
    f0, f1 = np.repeat(faces[:, 0], steps), np.repeat(faces[:, 1], steps)
    l0, l1 = np.repeat(local[:, 0], steps), np.repeat(local[:, 1], steps)
    tt = np.tile(t, E)
    start0 = m.faces[f0, l0]
    start1 = m.faces[f1, l1]
    t1 = np.where(start1 == start0, tt, 1.0 - tt)
    rows = np.arange(len(f0))
    b0 = np.zeros((len(f0), 3)); b0[rows, l0] = 1 - tt; b0[rows, (l0 + 1) % 3] = tt
    b1 = np.zeros((len(f1), 3)); b1[rows, l1] = 1 - t1; b1[rows, (l1 + 1) % 3] = t1
    return f0, b0, f1, b1


def random_bary(rng, n, include_edges=True):
    b = rng.dirichlet([1.0, 1.0, 1.0], n)
    if include_edges:
        k = n // 4
        b[np.arange(k), rng.integers(0, 3, k)] = 0.0   # some points exactly on edges
        b[:k] /= b[:k].sum(axis=1, keepdims=True)
    return b


def sphere_errors(m, radius, seed):
    """On a PatchMesh of a sphere centred at the origin: relative radial error of r_s and the
    cosine between its normal and the radial direction, at 20000 random points (a quarter on
    edges) and at every corner."""
    rng = np.random.default_rng(seed)
    fid = rng.integers(0, m.face_count, 20000)
    b = random_bary(rng, len(fid))
    fv, bv = vertex_samples(m.face_count)
    fid, b = np.concatenate([fid, fv]), np.concatenate([b, bv])
    r = m.evaluate(fid, b)
    rel = np.abs(np.linalg.norm(r, axis=1) - radius) / radius
    cos = np.einsum("ij,ij->i", m.normal(fid, b), r / np.linalg.norm(r, axis=1, keepdims=True))
    return rel, cos


#: Independent passes per image in the render comparisons, and the block |t| limit: the
#: difference of two renders is tested per block of pixels against the pass-to-pass
#: standard error (Student t with PASSES - 1 degrees of freedom; |t| > 6 over ~100 blocks
#: has a false-alarm probability below 1%).
PASSES = 16
T_LIMIT = 6.0


def passes(scene, spp, seed0=0, n=PASSES):
    """(n, H, W, C) stack of n renders of ``scene`` with seeds seed0, seed0 + 1, ..."""
    import mitsuba as mi

    return np.stack([np.array(mi.render(scene, spp=spp, seed=seed0 + k)) for k in range(n)])


def block_t(a, b, block=8):
    """Per-block t statistics of mean(a) - mean(b); a, b are (P, H, W, C) pass stacks."""
    P, H, W, C = a.shape
    def blocks(x):
        x = x[:, :H - H % block, :W - W % block].mean(axis=-1)
        return x.reshape(P, H // block, block, W // block, block).mean(axis=(2, 4))
    ba, bb = blocks(a), blocks(b)
    diff = ba.mean(0) - bb.mean(0)
    se = np.sqrt(ba.var(0, ddof=1) / P + bb.var(0, ddof=1) / P)
    return diff / np.maximum(se, 1e-6 * np.abs(ba.mean(0)).max() + 1e-12)


def studio_scene(obj, integrator, floor=True, pixel_format="rgb"):
    """The sphere tests' scene around ``obj`` (a unit sphere's size at the origin): camera,
    a floor touching it from below (unless ``floor`` is false), an area light and a sky;
    64 x 48 pixels (``pixel_format`` channels), box filter."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    d = {"type": "scene", "integrator": integrator,
         "sensor": {"type": "perspective", "fov": 32,
                    "to_world": T().look_at([0, -4, 1.5], [0, 0, 0], [0, 0, 1]),
                    "film": {"type": "hdrfilm", "width": 64, "height": 48,
                             "pixel_format": pixel_format, "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent"}},
         "obj": obj,
         "light": {"type": "rectangle",
                   "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [9, 9, 9]}},
                   "to_world": T().look_at([2, -2, 4], [0, 0, 0], [0, 0, 1])},
         "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.3, 0.3, 0.35]}}}
    if floor:
        d["floor"] = {"type": "rectangle", "bsdf": {"type": "diffuse"},
                      "to_world": T().translate([0, 0, -1]).scale(5)}
    return mi.load_dict(d)


def position_edge_pairs(m, steps=9):
    """Points along every edge shared by two faces *by position* (so the two sides of a split,
    sharp edge pair up too), seen from both faces: (f0, b0, f1, b1)."""
    pf, pl, start = position_interior_edges(m.vertices, m.faces, m.valid)
    pos = position_ids(m.vertices)
    t = np.tile(np.linspace(0.0, 1.0, steps), len(pf))
    out = []
    for s in range(2):
        f, l = np.repeat(pf[:, s], steps), np.repeat(pl[:, s], steps)
        tt = np.where(pos[m.faces[f, l]] == pos[np.repeat(start[:, s], steps)], t, 1.0 - t)
        b = np.zeros((len(f), 3))
        rows = np.arange(len(f))
        b[rows, l], b[rows, (l + 1) % 3] = 1.0 - tt, tt
        out += [f, b]
    return tuple(out)


def crack(m):
    f0, b0, f1, b1 = position_edge_pairs(m)
    return np.linalg.norm(m.evaluate(f0, b0) - m.evaluate(f1, b1), axis=1).max()
