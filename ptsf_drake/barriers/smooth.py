"""Box, capsule and cylinder barriers: C2 convex smoothings.

The squared Euclidean distance to a convex set is convex but only C1 (its
Hessian jumps where the closest feature changes: face to edge, side to cap).
The shapes below replace each ``max(s, 0)^2`` in it by the C2 convex spline
``psi_delta`` (zero for s <= -delta, cubic on |s| < delta, s^2 + delta^2/3
beyond), with ``max(s,0)^2 <= psi(s) <= max(s,0)^2 + delta^2/3``. Every
``s`` is a convex function of p, so ``sum psi(s_k)`` is convex and C2.
Subtracting ``n delta^2/3 + r^2`` (n terms) makes ``h >= 0`` imply a
distance >= r whatever the mix of faces, edges and corners.

``distance(p)``, for these shapes as for every shape, is the exact signed
distance to the surface the row guards: the obstacle grown by its clearance
(box, cylinder) or radius (capsule), and by :meth:`~Barrier.inflated`. For a
convex shape K grown by r (the Minkowski sum of K and a ball of radius r)
that is K's own signed distance minus r, exact inside and out.
"""

import math

import numpy as np

from ptsf_drake.barriers.base import Barrier, ShapeRows, row_products
from ptsf_drake.checks import (
    as_finite,
    as_nonnegative,
    as_rotation,
    as_vector3,
)
from ptsf_drake.errors import ConfigurationError


def _distance_from_excess(s: np.ndarray) -> float:
    """Signed distance of a point to an intersection of slabs/cylinders, from
    how far it exceeds each (``s_k > 0``: outside along k)."""
    outside = float(np.linalg.norm(np.maximum(s, 0.0)))
    return outside if outside > 0 else float(s.max())


def smooth_square(s: float, delta: float) -> tuple[float, float, float]:
    r"""``psi(s)``, ``psi'(s)``, ``psi''(s)``: a C2, convex ``max(s, 0)^2``.

    .. math:: \psi(s) = \begin{cases} 0 & s \le -\delta \\
              (s + \delta)^3 / (6 \delta) & |s| < \delta \\
              s^2 + \delta^2 / 3 & s \ge \delta \end{cases}

    ``psi''`` rises linearly from 0 to 2 on ``[-delta, delta]``.
    """
    if s <= -delta:
        return 0.0, 0.0, 0.0
    if s >= delta:
        return s * s + delta * delta / 3.0, 2.0 * s, 2.0
    u = s + delta
    return u**3 / (6.0 * delta), u * u / (2.0 * delta), u / delta


def smooth_square_array(s: np.ndarray, delta: np.ndarray):
    """:func:`smooth_square` of every entry of ``s`` (``delta`` broadcast)."""
    u = s + delta
    above = s >= delta
    below = s <= -delta
    psi = np.where(above, s * s + delta * delta / 3.0, u**3 / (6.0 * delta))
    d1 = np.where(above, 2.0 * s, u * u / (2.0 * delta))
    d2 = np.where(above, 2.0, u / delta)
    for x in (psi, d1, d2):
        x[below] = 0.0
    return psi, d1, d2


def _sums(x: np.ndarray) -> np.ndarray:
    return x.sum(axis=-1)


_SCALAR_ROWS = 12
"""Up to this many rows a box block evaluates ``psi`` on Python floats, one
branch per entry (:func:`_smooth_rows`): fewer numpy calls than the arrays
on so few, with the same formulas (bit for bit, ``tests/test_blocks.py``).
On the Panda teleop's 10 box rows, whose states have a coordinate within
delta of a face in 63 % of ticks, the arrays cost 1.09x the floats."""


def _smooth_rows(x: np.ndarray, half: list, consts: list):
    """``sign(x) psi'(|x| - a)`` and ``psi''(|x| - a)`` per entry of the
    (N, 3) ``x`` and ``sum_k psi(|x_k| - a_k)`` per row: :func:`smooth_square`
    of every entry, as :func:`smooth_square_array` computes it (``consts``:
    per row, delta and the denominators ``delta^2 / 3``, ``6 delta``, ``2
    delta``; psi = 0 below adds nothing to the sum)."""
    g, c, total = [], [], []
    for x_i, a_i, (d, dd3, d6, d2x) in zip(x.tolist(), half, consts, strict=True):
        psi_sum = 0.0
        for x_k, a_k in zip(x_i, a_i, strict=True):
            s = abs(x_k) - a_k
            if s >= d:
                psi_sum += s * s + dd3
                g.append(2.0 * s if x_k >= 0 else -(2.0 * s))
                c.append(2.0)
            elif s <= -d:
                g.append(0.0 if x_k >= 0 else -0.0)
                c.append(0.0)
            else:  # |s| < delta (or NaN, which the array form keeps too)
                u = s + d
                psi_sum += u**3 / d6
                d1 = u * u / d2x
                g.append(d1 if x_k >= 0 else -d1)
                c.append(u / d)
        total.append(psi_sum)
    n = len(total)
    return np.array(g).reshape(n, 3), np.array(c).reshape(n, 3), np.array(total)


class BoxRows(ShapeRows):
    """The box's rows on many points (:meth:`BoxBarrier.fill_row` per row).

    Axis-aligned boxes (``R_WB`` the identity) skip the rotations (exact:
    a product with the identity only adds zeros)."""

    row_by_row = False
    """Even a block of one row is evaluated here, not with ``fill_row``
    (``barriers/blocks.py``): fewer numpy calls."""

    def __init__(self, shapes):
        super().__init__(shapes)
        self.center = np.array([s.center_m for s in self.shapes]).reshape(-1, 3)
        self.half = np.array([s.half_extents_m for s in self.shapes]).reshape(-1, 3)
        self.R = np.array([s.R_WB for s in self.shapes]).reshape(-1, 3, 3)
        self.delta = np.array([s.smoothing_m for s in self.shapes])[:, None]
        self.offset = np.array([s._offset for s in self.shapes])
        self._aligned = bool((self.R - np.eye(3) == 0.0).all())
        self._half = self.half.tolist()
        self._consts = [
            (d, d * d / 3.0, 6.0 * d, 2.0 * d) for d in self.delta[:, 0].tolist()
        ]
        self._dd3 = self.delta * self.delta / 3.0
        self._minus_delta = -self.delta

    def _smooth_arrays(self, x):
        """:func:`_smooth_rows` with array operations: the outer branch
        everywhere (psi and its derivatives vanish below it), then the
        entries within delta of a face, usually none, recomputed (the
        formulas of :func:`smooth_square_array`, entry by entry)."""
        s = np.abs(x) - self.half
        above = s >= self.delta
        d1 = np.where(above, 2.0 * s, 0.0)
        psi = np.where(above, s * s + self._dd3, 0.0)
        d2 = np.where(above, 2.0, 0.0)
        band = ~(above | (s <= self._minus_delta))  # NaN too, as the array form
        if band.any():
            delta = np.broadcast_to(self.delta, s.shape)[band]
            u = s[band] + delta
            psi[band] = u**3 / (6.0 * delta)
            d1[band] = u * u / (2.0 * delta)
            d2[band] = u / delta
        return np.where(x >= 0, d1, -d1), d2, _sums(psi)

    def evaluate(self, p, K, b):
        aligned = self._aligned
        x = p - self.center
        if not aligned:
            x = np.einsum("nji,nj->ni", self.R, x)  # R' (p - c)
        if len(x) <= _SCALAR_ROWS:
            g, d2, psi_sum = _smooth_rows(x, self._half, self._consts)
        else:
            g, d2, psi_sum = self._smooth_arrays(x)
        grad = g if aligned else np.einsum("nij,nj->ni", self.R, g)
        row = row_products(grad, K)  # dh/dp [J, Jdot v, J v]
        b[:] = row[:, :-2]
        u = K[:, :, -1]
        if not aligned:
            u = np.einsum("ni,nij->nj", u, self.R)  # R' J v
        h = psi_sum - self.offset
        return h, row[:, -1].copy(), row[:, -2] + _sums(d2 * u * u)


class BoxBarrier(Barrier):
    r"""Keeps a point outside an (oriented) box, with a clearance.

    In the box frame B (centre ``center_m``, axes the columns of ``R_WB``,
    identity = axis-aligned), ``x = R_WB' (p - c)`` and ``s_k = |x_k| - a_k``
    with half-extents ``a``:

    .. math:: h(p) = \sum_{k=1}^{3} \psi_\delta(s_k) - \delta^2 - r^2

    where ``psi_delta`` is :func:`smooth_square` (delta = ``smoothing_m``) and r
    = ``clearance_m``. The exact squared distance ``d^2 = sum max(s_k, 0)^2``
    is only C1; this h is C2 and convex (each ``psi(|x_k| - a_k)`` is convex:
    psi is convex and non-decreasing, and it vanishes near ``x_k = 0`` since
    ``delta < a_k``). Its zero level set lies between the two rounded boxes

    .. math:: d(p) = r \quad\text{and}\quad d(p) = \sqrt{r^2 + \delta^2},

    so ``h >= 0`` implies a distance >= r from the box, i.e. ``distance(p)
    >= 0`` (the box grown by r, corners included, is unsafe), and every
    point farther than ``sqrt(r^2 + delta^2)`` from the box is safe (on a
    face, far from edges, the zero set is at ``sqrt(r^2 + 2 delta^2/3)``).
    With r = 0 the gradient on the zero set is only about delta in size; a
    clearance ``r`` of a few centimetres gives a barrier that behaves like
    the sphere's near its surface.

    Parameters (:meth:`~Barrier.parameters`): ``center_m`` (3),
    ``half_extents_m`` (3), ``R_WB`` (3 x 3, row-major), ``clearance_m``;
    ``smoothing_m`` is fixed when the filter is built.
    """

    parameter_fields = (
        ("center_m", (3,)),
        ("half_extents_m", (3,)),
        ("R_WB", (3, 3)),
        ("clearance_m", (1,)),
    )
    inflated_field = "clearance_m"
    block_type = BoxRows
    h_unit = "m^2"

    def __init__(
        self,
        *,
        center_m,
        half_extents_m,
        R_WB=None,
        clearance_m: float = 0.0,
        smoothing_m: float = 0.01,
        name: str = "box",
    ):
        self.center_m = as_vector3(center_m, "center_m")
        self.half_extents_m = as_vector3(half_extents_m, "half_extents_m")
        self.R_WB = np.eye(3) if R_WB is None else as_rotation(R_WB, "R_WB")
        self.clearance_m = as_nonnegative(clearance_m, "clearance_m")
        self.smoothing_m = as_finite(smoothing_m, "smoothing_m")
        a_min = float(self.half_extents_m.min())
        if a_min <= 0:
            raise ConfigurationError(
                f"half_extents_m={self.half_extents_m.tolist()} must all be > 0"
            )
        if not 0 < self.smoothing_m < a_min:
            raise ConfigurationError(
                f"smoothing_m={smoothing_m!r} must be in (0, {a_min:g}) (the "
                "smallest half-extent)"
            )
        self.name = name
        d = self.smoothing_m
        self._offset = d * d + self.clearance_m**2

    def _terms(self, p):
        x = self.R_WB.T @ (np.asarray(p, dtype=float) - self.center_m)
        sign = np.where(x >= 0, 1.0, -1.0)
        vals = [
            smooth_square(float(abs(x[k]) - self.half_extents_m[k]), self.smoothing_m)
            for k in range(3)
        ]
        return sign, np.array(vals)

    def value(self, p):
        _, vals = self._terms(p)
        return float(vals[:, 0].sum() - self._offset)

    def gradient(self, p):
        sign, vals = self._terms(p)
        return self.R_WB @ (sign * vals[:, 1])

    def hessian(self, p):
        _, vals = self._terms(p)
        return (self.R_WB * vals[:, 2]) @ self.R_WB.T

    def fill_row(self, b, p, K):
        """The row from one evaluation of the three terms: ``H = R
        diag(psi'') R'``, so ``v'J'HJv = sum_k psi''_k u_k^2``, ``u = R' J v``."""
        sign, vals = self._terms(p)
        row = (self.R_WB @ (sign * vals[:, 1])) @ K  # dh/dp [J, Jdot v, J v]
        b[:] = row[:-2]
        u = K[:, -1] @ self.R_WB
        h = float(vals[:, 0].sum() - self._offset)
        return h, float(row[-1]), float(row[-2]) + float(u @ (vals[:, 2] * u))

    def distance(self, p):
        """Exact signed distance to the guarded surface, the box grown by
        ``clearance_m``: the box's own signed distance minus the clearance."""
        x = self.R_WB.T @ (np.asarray(p, dtype=float) - self.center_m)
        s = np.abs(x) - self.half_extents_m
        return _distance_from_excess(s) - self.clearance_m

    def inflated(self, radius_m):
        """The same box with its clearance grown by ``radius_m`` (its
        ``distance`` then is to the grown surface, as for every shape)."""
        r = as_nonnegative(radius_m, "radius_m")
        return self._grown(
            BoxBarrier(
                center_m=self.center_m,
                half_extents_m=self.half_extents_m,
                R_WB=self.R_WB,
                clearance_m=self.clearance_m + r,
                smoothing_m=self.smoothing_m,
                name=self.name,
            ),
            r,
        )

    def _settings(self):
        return {"smoothing_m": self.smoothing_m, "name": self.name}

    def __repr__(self):
        return (
            f"BoxBarrier(center_m={self.center_m.tolist()}, "
            f"half_extents_m={self.half_extents_m.tolist()}, "
            f"R_WB={self.R_WB.tolist()}, clearance_m={self.clearance_m}, "
            f"smoothing_m={self.smoothing_m})"
        )


class _SegmentShape(Barrier):
    """Shared geometry of shapes around a segment from ``start_m`` to ``end_m``."""

    def __init__(self, start_m, end_m, radius_m, smoothing_m, name):
        self.start_m = as_vector3(start_m, "start_m")
        self.end_m = as_vector3(end_m, "end_m")
        axis = self.end_m - self.start_m
        self.length_m = float(np.linalg.norm(axis))
        if self.length_m < 1e-9:
            raise ConfigurationError(
                f"start_m={self.start_m.tolist()} and end_m={self.end_m.tolist()} "
                "must differ"
            )
        self.axis = axis / self.length_m
        self.radius_m = as_finite(radius_m, "radius_m")
        if self.radius_m <= 0:
            raise ConfigurationError(f"radius_m={radius_m!r} must be > 0")
        self.smoothing_m = as_finite(smoothing_m, "smoothing_m")
        self.name = name
        self._P = np.eye(3) - np.outer(self.axis, self.axis)  # onto the normal plane

    def _settings(self):
        return {"smoothing_m": self.smoothing_m, "name": self.name}

    def _split(self, p):
        """Axial coordinate t (0 at start) and the radial vector w."""
        r = np.asarray(p, dtype=float) - self.start_m
        t = float(self.axis @ r)
        return t, r - t * self.axis


class _SegmentRows(ShapeRows):
    """Stacked segment geometry: start, unit axis, length, radius, delta."""

    def __init__(self, shapes):
        super().__init__(shapes)
        self.start = np.array([s.start_m for s in self.shapes]).reshape(-1, 3)
        self.axis = np.array([s.axis for s in self.shapes]).reshape(-1, 3)
        self.length = np.array([s.length_m for s in self.shapes])
        self.radius = np.array([s.radius_m for s in self.shapes])
        self.delta = np.array([s.smoothing_m for s in self.shapes])
        self.offset = np.array([s._offset for s in self.shapes])

    def _split(self, p):
        r = p - self.start
        t = _sums(self.axis * r)
        return t, r - t[:, None] * self.axis


class CapsuleRows(_SegmentRows):
    """The capsule's rows on many points (:meth:`CapsuleBarrier.fill_row`)."""

    def evaluate(self, p, K, b):
        t, w = self._split(p)
        hi = smooth_square_array(t - self.length, self.delta)
        lo = smooth_square_array(-t, self.delta)
        grad = 2.0 * w + (hi[1] - lo[1])[:, None] * self.axis
        row = row_products(grad, K)
        b[:] = row[:, :-2]
        u = K[:, :, -1]
        s = _sums(self.axis * u)
        radial = u - s[:, None] * self.axis
        curvature = 2.0 * _sums(radial * radial) + (hi[2] + lo[2]) * s * s
        h = _sums(w * w) + hi[0] + lo[0] - self.offset
        return h, row[:, -1].copy(), row[:, -2] + curvature


class CylinderRows(_SegmentRows):
    """The cylinder's rows on many points (:meth:`CylinderBarrier.fill_row`)."""

    def evaluate(self, p, K, b):
        t, w = self._split(p)
        half = 0.5 * self.length
        t = t - half
        rho = np.sqrt(_sums(w * w))
        radial = smooth_square_array(rho - self.radius, self.delta)
        axial = smooth_square_array(np.abs(t) - half, self.delta)
        u = K[:, :, -1]
        s = _sums(self.axis * u)
        curved = radial[1] > 0.0  # then rho > R - delta > 0
        rho_safe = np.where(curved, rho, 1.0)
        n = np.where(curved[:, None], w / rho_safe[:, None], 0.0)
        grad = np.copysign(axial[1], t)[:, None] * self.axis + radial[1][:, None] * n
        c = _sums(n * u)
        tangential = u - s[:, None] * self.axis
        curvature = axial[2] * s * s + np.where(
            curved,
            radial[2] * c * c
            + (radial[1] / rho_safe) * (_sums(tangential * tangential) - c * c),
            0.0,
        )
        row = row_products(grad, K)
        b[:] = row[:, :-2]
        h = radial[0] + axial[0] - self.offset
        return h, row[:, -1].copy(), row[:, -2] + curvature


class CapsuleBarrier(_SegmentShape):
    r"""Keeps a point outside a capsule (a segment swept by a ball).

    With the axial coordinate ``t = u' (p - p0)`` (u the unit axis, L the
    length) and the radial part ``w = (I - u u') (p - p0)``, the squared
    distance to the segment is ``|w|^2 + max(t - L, 0)^2 + max(-t, 0)^2``
    (C1: its Hessian jumps from ``2 (I - u u')`` to ``2 I`` at the caps).
    Here

    .. math:: h(p) = |w|^2 + \psi_\delta(t - L) + \psi_\delta(-t)
              - R^2 - \delta^2/3,

    C2 and convex (:func:`smooth_square`, delta = ``smoothing_m`` <= L/2).
    With ``d_s`` the distance to the segment, ``d_s^2 - R^2 - delta^2/3 <= h
    <= d_s^2 - R^2``: ``h >= 0`` implies ``distance(p) >= 0`` (the capsule
    is unsafe), and points with ``d_s >= sqrt(R^2 + delta^2/3)`` (a margin
    of about ``delta^2 / (6 R)``) are safe.

    Parameters (:meth:`~Barrier.parameters`): ``start_m`` (3), ``end_m`` (3),
    ``radius_m``; ``smoothing_m`` is fixed when the filter is built.
    """

    parameter_fields = (("start_m", (3,)), ("end_m", (3,)), ("radius_m", (1,)))
    inflated_field = "radius_m"
    block_type = CapsuleRows
    h_unit = "m^2"

    def __init__(
        self,
        *,
        start_m,
        end_m,
        radius_m: float,
        smoothing_m: float = 0.01,
        name: str = "capsule",
    ):
        super().__init__(start_m, end_m, radius_m, smoothing_m, name)
        if not 0 < self.smoothing_m <= 0.5 * self.length_m:
            raise ConfigurationError(
                f"smoothing_m={smoothing_m!r} must be in (0, {0.5 * self.length_m:g}]"
                " (half the capsule's length)"
            )
        d = self.smoothing_m
        self._offset = self.radius_m**2 + d * d / 3.0

    def _caps(self, t):
        return (
            smooth_square(t - self.length_m, self.smoothing_m),
            smooth_square(-t, self.smoothing_m),
        )

    def value(self, p):
        t, w = self._split(p)
        hi, lo = self._caps(t)
        return float(w @ w + hi[0] + lo[0] - self._offset)

    def gradient(self, p):
        t, w = self._split(p)
        hi, lo = self._caps(t)
        return 2.0 * w + (hi[1] - lo[1]) * self.axis

    def hessian(self, p):
        t, _ = self._split(p)
        hi, lo = self._caps(t)
        return 2.0 * self._P + (hi[2] + lo[2]) * np.outer(self.axis, self.axis)

    def fill_row(self, b, p, K):
        """The row from one evaluation of the caps: ``H = 2 (I - a a') +
        (psi''_hi + psi''_lo) a a'`` with a the unit axis."""
        t, w = self._split(p)
        hi, lo = self._caps(t)
        row = (2.0 * w + (hi[1] - lo[1]) * self.axis) @ K
        b[:] = row[:-2]
        u = K[:, -1]
        s = float(self.axis @ u)
        radial = u - s * self.axis
        curvature = 2.0 * float(radial @ radial) + (hi[2] + lo[2]) * s * s
        h = float(w @ w + hi[0] + lo[0] - self._offset)
        return h, float(row[-1]), float(row[-2]) + curvature

    def distance(self, p):
        """Exact signed distance to the capsule (grown, if it was)."""
        t, w = self._split(p)
        axial = max(t - self.length_m, -t, 0.0)
        return float(math.hypot(np.linalg.norm(w), axial) - self.radius_m)

    def inflated(self, radius_m):
        """The capsule with its radius grown by ``radius_m``."""
        r = as_nonnegative(radius_m, "radius_m")
        return self._grown(
            CapsuleBarrier(
                start_m=self.start_m,
                end_m=self.end_m,
                radius_m=self.radius_m + r,
                smoothing_m=self.smoothing_m,
                name=self.name,
            ),
            r,
        )

    def __repr__(self):
        return (
            f"CapsuleBarrier(start_m={self.start_m.tolist()}, "
            f"end_m={self.end_m.tolist()}, radius_m={self.radius_m}, "
            f"smoothing_m={self.smoothing_m})"
        )


class CylinderBarrier(_SegmentShape):
    r"""Keeps a point outside a solid cylinder with flat ends, with a clearance.

    With ``rho = |w|`` the distance to the axis, ``t`` the axial coordinate
    measured from the middle and ``L/2`` the half-length, ``s_1 = rho - R``
    and ``s_2 = |t| - L/2`` (both convex in p), the exact squared distance is
    ``max(s_1, 0)^2 + max(s_2, 0)^2`` and

    .. math:: h(p) = \psi_\delta(s_1) + \psi_\delta(s_2) - 2\delta^2/3 - r^2,

    C2 and convex for ``delta < min(R, L/2)`` (then psi vanishes where
    ``rho`` or ``|t|`` is not smooth). ``h >= 0`` implies a distance >= r
    from the cylinder, i.e. ``distance(p) >= 0`` (the cylinder grown by r is
    unsafe), and points farther than ``sqrt(r^2 + 2 delta^2/3)`` from the
    cylinder are safe.

    Parameters (:meth:`~Barrier.parameters`): ``start_m`` (3), ``end_m`` (3),
    ``radius_m``, ``clearance_m``; ``smoothing_m`` is fixed when the filter
    is built.
    """

    parameter_fields = (
        ("start_m", (3,)),
        ("end_m", (3,)),
        ("radius_m", (1,)),
        ("clearance_m", (1,)),
    )
    inflated_field = "clearance_m"
    block_type = CylinderRows
    h_unit = "m^2"

    def __init__(
        self,
        *,
        start_m,
        end_m,
        radius_m: float,
        clearance_m: float = 0.0,
        smoothing_m: float = 0.01,
        name: str = "cylinder",
    ):
        super().__init__(start_m, end_m, radius_m, smoothing_m, name)
        limit = min(self.radius_m, 0.5 * self.length_m)
        if not 0 < self.smoothing_m < limit:
            raise ConfigurationError(
                f"smoothing_m={smoothing_m!r} must be in (0, {limit:g}) (the "
                "smaller of the radius and the half-length)"
            )
        self.clearance_m = as_nonnegative(clearance_m, "clearance_m")
        d = self.smoothing_m
        self._offset = 2.0 * d * d / 3.0 + self.clearance_m**2

    def _terms(self, p):
        t, w = self._split(p)
        t -= 0.5 * self.length_m
        rho = float(np.linalg.norm(w))
        radial = smooth_square(rho - self.radius_m, self.smoothing_m)
        axial = smooth_square(abs(t) - 0.5 * self.length_m, self.smoothing_m)
        return t, w, rho, radial, axial

    def value(self, p):
        *_, radial, axial = self._terms(p)
        return float(radial[0] + axial[0] - self._offset)

    def gradient(self, p):
        t, w, rho, radial, axial = self._terms(p)
        g = math.copysign(axial[1], t) * self.axis
        if radial[1] > 0.0:  # then rho > R - delta > 0
            g = g + radial[1] * w / rho
        return g

    def hessian(self, p):
        _, w, rho, radial, axial = self._terms(p)
        H = axial[2] * np.outer(self.axis, self.axis)
        if radial[1] > 0.0 or radial[2] > 0.0:
            n = w / rho
            # d2 psi(rho) = psi'' n n' + psi' (P - n n') / rho
            H = H + radial[2] * np.outer(n, n)
            H = H + (radial[1] / rho) * (self._P - np.outer(n, n))
        return H

    def fill_row(self, b, p, K):
        """The row from one evaluation of the terms: with n = w / rho, ``H =
        psi''_ax a a' + psi''_rad n n' + (psi'_rad / rho) (I - a a' - n n')``."""
        t, w, rho, radial, axial = self._terms(p)
        u = K[:, -1]
        s = float(self.axis @ u)
        grad = math.copysign(axial[1], t) * self.axis
        curvature = axial[2] * s * s
        if radial[1] > 0.0:  # then rho > R - delta > 0
            n = w / rho
            grad = grad + radial[1] * n
            c = float(n @ u)
            tangential = u - s * self.axis
            curvature += radial[2] * c * c + (radial[1] / rho) * (
                float(tangential @ tangential) - c * c
            )
        row = grad @ K
        b[:] = row[:-2]
        h = float(radial[0] + axial[0] - self._offset)
        return h, float(row[-1]), float(row[-2]) + curvature

    def distance(self, p):
        """Exact signed distance to the guarded surface, the cylinder grown by
        ``clearance_m``: the cylinder's own signed distance minus the
        clearance."""
        t, w = self._split(p)
        s = np.array(
            [
                np.linalg.norm(w) - self.radius_m,
                abs(t - 0.5 * self.length_m) - 0.5 * self.length_m,
            ]
        )
        return _distance_from_excess(s) - self.clearance_m

    def inflated(self, radius_m):
        """The same cylinder with its clearance grown by ``radius_m`` (its
        ``distance`` then is to the grown surface, as for every shape)."""
        r = as_nonnegative(radius_m, "radius_m")
        return self._grown(
            CylinderBarrier(
                start_m=self.start_m,
                end_m=self.end_m,
                radius_m=self.radius_m,
                clearance_m=self.clearance_m + r,
                smoothing_m=self.smoothing_m,
                name=self.name,
            ),
            r,
        )

    def __repr__(self):
        return (
            f"CylinderBarrier(start_m={self.start_m.tolist()}, "
            f"end_m={self.end_m.tolist()}, radius_m={self.radius_m}, "
            f"clearance_m={self.clearance_m}, smoothing_m={self.smoothing_m})"
        )
