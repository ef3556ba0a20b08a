"""Newton's starting points in a candidate patch: from the prism's map, the nearest of a
fixed set of seeds, or the centroid of the prism's sub-triangle (independent prisms).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..surface.geometry import grid_bary
from ..surface.paper import array4_type
from .newton import _clamp

def _frame(d):
    """Two unit vectors completing unit d to an orthonormal frame (Duff et al. 2017); generic
    over precision, unlike ``mi.coordinate_system``."""
    sign = dr.sign(d.z)
    a = -1.0 / (sign + d.z)
    b = d.x * d.y * a
    Array3 = type(d)
    return (Array3(1.0 + sign * d.x * d.x * a, sign * b, -sign * d.x),
            Array3(b, sign + d.y * d.y * a, -d.y))


def _initial_guesses(ps, candidate, prism, from_prism, prism_diameter, o, d, t_entry, active):
    """Two starting points for Newton, whether the ray is oblique to the patch, the size of
    the prism (or patch) and the map from ray parameter to barycentrics.

    Reached through one of its prisms, a patch's first guess is where the ray meets the plane
    through the surface points at the corners of that prism's sub-triangle (for rays nearly
    parallel to it, the projection of the prism entry point), mapped to the patch's
    barycentrics: the prism is a thin shell around that piece of the surface, so the guess is
    next to the root. A patch reached otherwise (across an edge from its neighbour) starts
    likewise on the offset triangle T(s_mid) (corners p_i + s_mid n_i, the guide field's
    level set at the patch's mean offset), whose points have guide coordinates (b, s_mid)
    exactly. Both maps are precomputed (:func:`guess_maps`): three packets of the prism's
    record. The second guess (for a retry at grazing incidence, where the 2-D Newton map
    folds) maps the ray point half a prism diameter past the entry."""
    Float = type(t_entry)
    Array4 = array4_type(Float)
    Array3 = type(o)
    row = dr.select(from_prism, prism, ps.prism_count + candidate)
    plane = ps.records.plane(row, active, Array4)     # unit normal, offset
    map1 = ps.records.map(row, 0, active, Array4)     # x -> b1
    map2 = ps.records.map(row, 1, active, Array4)
    nrm = Array3(plane.x, plane.y, plane.z)
    dn = dr.dot(d, nrm)
    cos = dr.abs(dn)
    steep = cos > 0.2
    t_plane = (plane.w - dr.dot(nrm, o)) / dr.select(steep, dn, 1.0)

    def bary(t):
        x = Array3(o + t * d)
        return _clamp(map1(x), map2(x), 0.0)

    far = dr.select(from_prism, Float(prism_diameter),
                    dr.gather(Float, ps.diameter, candidate, active & ~from_prism))
    t_centre = _nearest_centre(ps, row, map1, map2, o, d, t_entry, far, active)
    return (bary(dr.select(steep, t_plane, t_entry)),
            bary(dr.select(steep, t_entry, t_centre)), cos < 0.5, far, bary)


def _nearest_centre(ps, row, map1, map2, o, d, t_entry, far, active):
    """The ray parameter in [t_entry, t_entry + far] whose point the prism's map sends
    nearest (in barycentrics) to where it sends the centre of the prism's ball: the ray's
    passage through the middle of the prism's piece of the patch, the second start of a
    ray that is not steep.

    Half a diameter past the entry instead (the start before) lies outside the prism
    where a ray crosses a needle prism sideways: drop.obj's tip sub-triangles, 0.53 long
    and 0.03 wide, whose walls the mitre pushes out by about their width; a ray at
    |cos| 0.19 crossed one over 0.17, its root 0.08 past the entry, and both starts (the
    entry maps 0.2 outside the sub-triangle, 0.3 past the entry maps 0.25 outside) led
    Newton off the patch. The map is affine, b(t) = b(t_entry) + (t - t_entry) b', so the
    nearest point is a projection."""
    Float = type(t_entry)
    Array3 = type(o)
    centre = Array3(ps.records.ball(row, active).centre)
    c1, c2 = map1(centre), map2(centre)
    x = Array3(o + t_entry * d)
    r1, r2 = c1 - map1(x), c2 - map2(x)
    p1, p2 = map1.packet, map2.packet
    g1 = dr.dot(Array3(p1.x, p1.y, p1.z), d)            # b' along the ray
    g2 = dr.dot(Array3(p2.x, p2.y, p2.z), d)
    norm2 = g1 * g1 + g2 * g2
    dt = dr.select(norm2 > 0.0, (r1 * g1 + r2 * g2) / dr.select(norm2 > 0.0, norm2, 1.0), 0.0)
    return t_entry + dr.clip(dt, 0.0, Float(far))


def _seed_points():
    """Barycentrics (b1, b2) of the seeds of :func:`_nearest_seed`: the grid of the patch cut
    3 x 3 (10 points), and 0.9, 0.97 and 0.995 of the way to each corner along its median
    (9 points), where a corner normal leaning far from the face normal packs much of the
    parameter triangle into little surface."""
    pts = [tuple(b[:2]) for b in grid_bary(3)]
    for c in range(3):
        for w in (0.9, 0.97, 0.995):
            b = [0.5 * (1.0 - w)] * 3
            b[c] = w
            pts.append((b[0], b[1]))
    return tuple((float(x), float(y)) for x, y in pts)


#: The seeds of :func:`_nearest_seed` (19 points).
SEEDS = _seed_points()


def _nearest_seed(patch, o, d):
    """Of the patch's surface points at SEEDS, the barycentrics of the one nearest the ray
    (o, d): Newton's last start where both of the prism's guesses lost the patch.

    The guesses map the ray through one prism's affine map, which inverts r_s only near
    that prism's sub-triangle. Near a corner whose normal leans far from the face normal
    r_s compresses the parameter triangle (its Jacobian falls by 6x over the patch), and
    the map sends the ray's points to the far side of the patch, where Newton leaves it:
    thingi68254.stl, patch 32 (n . N = 0.49, 0.58, 0.49), a ray at |cos| 0.64 that enters
    its shell through the wall at one corner's sub-triangle, the guess clamped to another
    corner, the root at (0.63, 0.33); drop.obj, the needle fan at its tip (the tip's
    n . N = 0.45), roots at b3 = 0.89 to 0.999 with the guesses at b3 = 0.7. 19 surface
    points (no derivatives), only for candidates that found nothing."""
    Float = type(o.x)
    best = dr.full(Float, dr.inf, dr.width(o.x))
    b1, b2 = Float(SEEDS[0][0]), Float(SEEDS[0][1])
    for s1, s2 in SEEDS:
        r, _, _ = patch.jet(Float(s1), Float(s2), False)
        v = r - o
        t = dr.dot(v, d)
        dist = dr.squared_norm(v) - t * t
        closer = dist < best
        best = dr.select(closer, dist, best)
        b1, b2 = dr.select(closer, s1, b1), dr.select(closer, s2, b2)
    return b1, b2


def _loose_start(local, k, Float):
    """Newton's start in a prism of a patch with independent prisms: the barycentrics
    (b1, b2) of the centroid of its sub-triangle (index ``local`` of the patch cut k x k,
    the inverse of :func:`sub_triangle`).

    The prism's plane guess maps the ray through the affine map of its sub-triangle's
    surface corners, which a corner normal near the face's plane distorts (the surface
    packs much of the parameter triangle into little space there): on moebius.ply's
    patches 1385, 1401 and 1417 (n . N 0.05 to 0.2) the guesses of the prism holding the
    root lay 0.05 to 0.15 off it, in the basin of a second root 1e-3 to 6e-3 of the
    diagonal farther along the ray, and its own centroid in the root's basin."""
    up_count = (k * (k + 1)) // 2
    up = local < up_count
    m = dr.select(up, k, k - 1)                    # rows of up (down) triangles: m - i each
    rank = dr.select(up, local, local - up_count)
    before = lambda i: i * m - (i * (i - dr.minimum(i, 1))) // 2     # entries before row i
    a = 2.0 * Float(m) + 1.0
    i = mi.UInt32(dr.maximum(dr.floor(0.5 * (a - dr.safe_sqrt(a * a - 8.0 * Float(rank)))), 0.0))
    i = dr.select(before(i + 1) <= rank, i + 1, i)         # against rounding in the root
    i = dr.select((i > 0) & (before(i) > rank), i - 1, i)
    j = rank - before(i)
    third = dr.select(up, 1.0 / 3.0, 2.0 / 3.0)
    kf = Float(k)
    return (Float(i) + third) / kf, (Float(j) + third) / kf
