"""The kernel's packed prism records: one layout, written from NumPy, read by name in Dr.Jit.

Every prism q (:mod:`sphere_patch.trace.hulls`, k^2 per patch) has one record of eight packets of
four float32 values (:class:`~sphere_patch.surface.paper.PackedRows`, so one packet is one
gather); rows Q + f after the Q prism rows hold patch f's guess map and its normal cone only. :data:`PRISM_FIELDS`
is the one definition of what sits where: :func:`pack_prisms` writes the fields by name and
:class:`PrismRecords` reads them by name, so no other code knows a packet or lane number.

======  =======================================================  ==========================
packet  values                                                   written by
======  =======================================================  ==========================
plane   unit normal (3), offset of the plane through the         :func:`guess_maps`
        surface points at the sub-triangle's corners
map1    x -> b1 of the projection onto that plane: coefficients  :func:`guess_maps`
        (3), constant
map2    likewise x -> b2                                         :func:`guess_maps`
cone    axis of the normals (3), sin(stop_q); in patch rows the  :mod:`sphere_patch.trace.sheets`
        patch's own normal cone (axis, sin of its half-angle)
ball    centre (3), radius of a ball holding the prism           :mod:`sphere_patch.trace.sheets`
clear   clearance thresholds W (3), sin(alpha_q)                 :mod:`sphere_patch.trace.sheets`
info    diameter, sin(spread_q), k << 16 | local index (bits),   :mod:`sphere_patch.trace.patchset`
        patch (bits)
walls   the patch across each of the three walls (bits)          :mod:`sphere_patch.trace.patchset`
======  =======================================================  ==========================

"(bits)": a uint32 stored bit for bit in a float32 slot (``view``), read back with
``reinterpret_array``. The patch across a wall is :data:`INTERNAL` where the wall lies inside
the patch and :data:`INVALID` on a boundary.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from ..surface.paper import PackedRows

#: No patch (a miss, a boundary edge).
INVALID = 0xFFFFFFFF
#: The patch across a wall between two prisms of the same patch.
INTERNAL = 0xFFFFFFFE

#: Packet names, in record order.
PACKETS = ("plane", "map1", "map2", "cone", "ball", "clear", "info", "walls")
#: field -> (packet, first lane, lanes, stored as uint32 bits)
PRISM_FIELDS = {
    "guess": ("plane", 0, 12, False),       # the three packets of guess_maps, as one row
    "cone_axis": ("cone", 0, 3, False),
    "sin_stop": ("cone", 3, 1, False),
    "ball": ("ball", 0, 4, False),           # centre, radius
    "clear": ("clear", 0, 3, False),         # thresholds W_1..3
    "sin_alpha": ("clear", 3, 1, False),
    "diameter": ("info", 0, 1, False),
    "sin_spread": ("info", 1, 1, False),
    "code": ("info", 2, 1, True),            # k << 16 | index of the prism in its patch
    "patch": ("info", 3, 1, True),
    "walls": ("walls", 0, 3, True),
}
#: Columns of a :func:`guess_maps` row (and of the record's first 12 values).
GUESS_NORMAL, GUESS_OFFSET = slice(0, 3), 3
#: (coefficients, constant) of the maps x -> b1 and x -> b2 in a guess-map row
GUESS_MAPS = ((slice(4, 7), 7), (slice(8, 11), 11))


def pack_prisms(count, fields):
    """(count, 32) float32 records from ``fields``: name (:data:`PRISM_FIELDS`) -> array of
    leading dimension <= count, written to the first rows (others stay zero)."""
    rec = np.zeros((count, 4 * len(PACKETS)), np.float32)
    bits = rec.view(np.uint32)
    for name, values in fields.items():
        packet, lane, lanes, as_bits = PRISM_FIELDS[name]
        at = 4 * PACKETS.index(packet) + lane
        values = np.asarray(values).reshape(len(values), lanes)
        if as_bits:
            bits[:len(values), at:at + lanes] = values.astype(np.uint32)
        else:
            rec[:len(values), at:at + lanes] = values
    return rec


def guess_maps(corners, bary):
    """Newton's starting maps of triangles with ``corners`` (T, 3, 3) whose corners have patch
    barycentrics ``bary`` (T, 3, 3): (T, 12) rows of the unit normal and offset of the
    triangle's plane, then two affine maps x -> b1, x -> b2 (3 coefficients and a constant
    each, :data:`GUESS_MAPS`) that give the patch barycentrics of x's orthogonal projection
    onto that plane. Degenerate triangles map every point to their first corner and have a
    zero normal (so no ray counts as steep)."""
    corners = np.asarray(corners, np.float64)
    bary = np.asarray(bary, np.float64)
    u, v = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    n = np.cross(u, v)
    length = np.linalg.norm(n, axis=1)
    ok = length > 0
    n = np.where(ok[:, None], n / np.where(ok, length, 1.0)[:, None], 0.0)
    # weights (w1, w2) of u, v in the projection of x: Gram^-1 [u; v] (x - X0)
    uu, uv, vv = (u * u).sum(1), (u * v).sum(1), (v * v).sum(1)
    det = uu * vv - uv * uv
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    w1 = (vv[:, None] * u - uv[:, None] * v) * inv
    w2 = (uu[:, None] * v - uv[:, None] * u) * inv
    rows = [n, (n * corners[:, 0]).sum(1, keepdims=True)]
    for c in range(2):   # b_c = bary[0, c] + w1 (bary[1, c] - bary[0, c]) + w2 (...)
        lin = (bary[:, 1, c] - bary[:, 0, c])[:, None] * w1 + \
              (bary[:, 2, c] - bary[:, 0, c])[:, None] * w2
        rows += [lin, (bary[:, 0, c] - (lin * corners[:, 0]).sum(1))[:, None]]
    return np.concatenate(rows, axis=1)


def map_points(guess, points):
    """Patch barycentrics (P, M, 3) of ``points`` (P, M, 3) under the guess maps ``guess``
    (P, 12), in float64 (the host-side twin of :meth:`AffineMap.__call__`)."""
    b = [np.einsum("pck,pk->pc", points, guess[:, lin]) + guess[:, const:const + 1]
         for lin, const in GUESS_MAPS]
    return np.stack([b[0], b[1], 1.0 - b[0] - b[1]], axis=2)


# --------------------------------------------------------------------------------------
# Dr.Jit side: named views of the packets a kernel gathers


def bits(x):
    """The uint32 stored bit for bit in float32 ``x``."""
    return dr.reinterpret_array(mi.UInt32, x)


@dataclasses.dataclass
class AffineMap:
    """x -> a . x + c, from one packet (a in xyz, c in w)."""

    packet: dr.ArrayBase   # mi.Vector4f, or a float64 Array4

    def __call__(self, x):
        p = self.packet
        return dr.dot(type(x)(p.x, p.y, p.z), x) + p.w


@dataclasses.dataclass
class Cone:
    """A packet holding an axis (xyz) and the sine of a half-angle (w): the ``cone`` packet
    (sin stop_q) and, with ``sin`` from ``clear``, the own-prism cone (sin alpha_q)."""

    packet: mi.Vector4f

    @property
    def axis(self) -> mi.Vector3f:
        p = self.packet
        return mi.Vector3f(p.x, p.y, p.z)

    @property
    def sin(self) -> mi.Float:
        return self.packet.w


@dataclasses.dataclass
class Ball:
    packet: mi.Vector4f

    @property
    def centre(self) -> mi.Point3f:
        p = self.packet
        return mi.Point3f(p.x, p.y, p.z)

    @property
    def radius(self) -> mi.Float:
        return self.packet.w

    def holds(self, x: mi.Point3f) -> mi.Bool:
        return dr.norm(x - self.centre) <= self.radius


@dataclasses.dataclass
class Clearance:
    """Thresholds W_1..3 on the patch barycentrics of the guess map (:mod:`sphere_patch.trace.sheets`)
    and sin(alpha_q)."""

    packet: mi.Vector4f

    @property
    def w(self):
        return self.packet.x, self.packet.y, self.packet.z

    @property
    def sin_alpha(self) -> mi.Float:
        return self.packet.w


@dataclasses.dataclass
class Info:
    packet: mi.Vector4f

    @property
    def diameter(self) -> mi.Float:
        return self.packet.x

    @property
    def sin_spread(self) -> mi.Float:
        return self.packet.y

    @property
    def level(self) -> mi.UInt32:
        """k, the patch's subdivision"""
        return bits(self.packet.z) >> 16

    @property
    def local(self) -> mi.UInt32:
        """the prism's index among its patch's k^2"""
        return bits(self.packet.z) & 0xFFFF

    @property
    def patch(self) -> mi.UInt32:
        return bits(self.packet.w)


@dataclasses.dataclass
class PrismRecords:
    """The packed records (:class:`~sphere_patch.surface.paper.PackedRows`) and one accessor per
    packet; each accessor is one packet gather of rows ``row``."""

    rows: PackedRows

    def _packet(self, row, name, active, Array4=None):
        """One packet, as an ``mi.Vector4f``, then converted to ``Array4`` where given (the
        precision of a float64 Newton solve)."""
        p = mi.Vector4f(self.rows.packet(row, PACKETS.index(name), active))
        return p if Array4 is None else Array4(p)

    def plane(self, row, active=True, Array4=None):
        """unit normal (xyz) and offset (w) of the guess plane"""
        return self._packet(row, "plane", active, Array4)

    def map(self, row, c, active=True, Array4=None) -> AffineMap:
        """x -> b_{c+1}, c = 0, 1"""
        return AffineMap(self._packet(row, ("map1", "map2")[c], active, Array4))

    def cone(self, row, active=True) -> Cone:
        return Cone(self._packet(row, "cone", active))

    def ball(self, row, active=True) -> Ball:
        return Ball(self._packet(row, "ball", active))

    def clear(self, row, active=True) -> Clearance:
        return Clearance(self._packet(row, "clear", active))

    def info(self, row, active=True) -> Info:
        return Info(self._packet(row, "info", active))

    def wall_patch(self, row, side, active=True) -> mi.UInt32:
        """The patch across wall ``side`` (0, 1, 2 per lane) of the prism."""
        w = self._packet(row, "walls", active)
        return bits(dr.select(side == 0, w.x, dr.select(side == 1, w.y, w.z)))
