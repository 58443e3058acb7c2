r"""Self-collision: a row that keeps two spheres of the robot apart.

Both centres move, so the barrier is a function of their difference
``d = p_a - p_b`` (the sphere barrier's form, eq. 56, with the obstacle's
centre replaced by the other point):

.. math:: h = \|d\|^2 - r^2, \qquad \frac{\partial h}{\partial d} = 2 d^T,
          \qquad r = r_a + r_b .

Along the motion ``d`` has the relative Jacobian ``J_d = J_a - J_b`` and the
relative bias ``(Jdot v)_d = Jdot_a v - Jdot_b v`` (eqs. 19-20 of each point,
subtracted), so eqs. 22-24 and 45 give

.. math:: \dot h = 2 d^T J_d v, \qquad
          \ddot h = b^T \nu + \ddot h_{drift}, \quad
          b^T = 2 d^T J_d, \quad
          \ddot h_{drift} = 2 d^T (\dot J v)_d + 2 \|J_d v\|^2

(the last term is ``v' J_d' H J_d v`` with ``H = 2 I``). On one rigid body
h is constant and b = 0: :func:`~ptsf_drake.scene.scene_barriers` makes no
row for such a pair.

:class:`SelfCollisionBarrier` is one row in the filter's protocol
(``bind_row``, ``barriers/base.py``: the per-row reference);
:func:`self_collision_rows` computes many pairs at once from stacked
kinematics, :class:`SelfCollisionBlock` wraps it as a block of rows, and
:class:`SelfCollisionRows` is that block in the filter's block protocol
(``barriers/blocks.py``), the barrier's ``block_type``.
"""

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers.base import RowFunction
from ptsf_drake.barriers.blocks import RowBlock
from ptsf_drake.checks import as_finite
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint


class SelfCollisionRows(RowBlock):
    """Every self-collision row of a filter as one block (``barriers/blocks.py``):
    :class:`SelfCollisionBlock` on the filter's control points."""

    @classmethod
    def control_points(cls, item):
        return (item.point_a, item.point_b)

    def __init__(self, items, rows, plant, points, inputs):
        for item in items:
            for point in (item.point_a, item.point_b):
                if not plant.HasFrameNamed(point.frame):
                    raise ConfigurationError(
                        f"{item.label}: frame {point.frame!r} is not a frame of "
                        "the plant"
                    )
        self.block = SelfCollisionBlock.from_barriers(items, rows, points)
        self.rows = self.block.rows

    def fill(self, kin, q, v, A, h, hdot, drift):
        self.block.fill(kin, q, v, A, h, hdot, drift)


@dataclass(frozen=True)
class SelfCollisionBarrier:
    """Keeps the sphere on ``point_a`` and the one on ``point_b`` apart.

    Attributes:
        point_a, point_b: the spheres' centres (two different control points,
            usually on two bodies of the robot).
        radius_m: the sum of the two radii (> 0): the least distance allowed
            between the centres.
        name: a label for logs (default ``"<frame a>|<frame b>"``).
    """

    point_a: ControlPoint
    point_b: ControlPoint
    radius_m: float
    name: str = ""

    def __post_init__(self):
        for field in ("point_a", "point_b"):
            value = getattr(self, field)
            if not isinstance(value, ControlPoint):
                raise ConfigurationError(f"{field}={value!r} must be a ControlPoint")
        if self.point_a == self.point_b:
            raise ConfigurationError(
                f"point_a and point_b are the same point {self.point_a!r}; a "
                "self-collision row needs two points"
            )
        r = as_finite(self.radius_m, "radius_m")
        if r <= 0:
            raise ConfigurationError(
                f"radius_m={self.radius_m!r} must be > 0 (the sum of the radii)"
            )
        object.__setattr__(self, "radius_m", r)

    @property
    def label(self) -> str:
        return self.name or f"{self.point_a.frame}|{self.point_b.frame}"

    block_type = SelfCollisionRows
    h_unit = "m^2"
    """The filter computes these rows together (:class:`SelfCollisionRows`)."""

    def bind_row(
        self, plant: MultibodyPlant, points: list[ControlPoint]
    ) -> RowFunction:
        """This pair's row in a filter on ``plant`` (see ``barriers/base.py``).

        Appends both points to ``points`` (once each) and returns
        ``fill_row(b, q, v, P, K) -> (h, hdot, hddot_drift)`` (module
        docstring) from the points' ``P[k]`` and ``K[k] = [J, Jdot v, J v]``.
        """
        for point in (self.point_a, self.point_b):
            if not plant.HasFrameNamed(point.frame):
                raise ConfigurationError(
                    f"{self.label}: frame {point.frame!r} is not a frame of the plant"
                )
            if point not in points:
                points.append(point)
        ka, kb = points.index(self.point_a), points.index(self.point_b)
        r2 = self.radius_m**2
        Kd = np.empty((3, plant.num_velocities() + 2), order="F")

        def fill_row(b, q, v, P, K):
            d = P[ka] - P[kb]
            np.subtract(K[ka], K[kb], out=Kd)  # [J_d, (Jdot v)_d, J_d v]
            row = d @ Kd
            np.multiply(row[:-2], 2.0, out=b)  # eq. 24
            jv = Kd[:, -1]
            return (
                float(d @ d) - r2,
                2.0 * float(row[-1]),  # eq. 45
                2.0 * float(row[-2]) + 2.0 * float(jv @ jv),  # eq. 22 at nu = 0
            )

        return fill_row


def self_collision_rows(
    P: np.ndarray,
    J: np.ndarray,
    Jdot_v: np.ndarray,
    Jv: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    r: np.ndarray,
    out_A: np.ndarray,
    out_h: np.ndarray,
    out_hdot: np.ndarray,
    out_drift: np.ndarray,
) -> None:
    """The rows of the pairs ``(i[k], j[k])`` of control points, at once.

    Args:
        P, J, Jdot_v, Jv: the stacked kinematics of the N control points,
            shapes (N, 3), (N, 3, n), (N, 3), (N, 3).
        i, j: integer arrays (m,): the points of each pair.
        r: (m,) the sums of the radii.
        out_A: (m, n), receives ``b_k = 2 d_k' J_d`` (eq. 24).
        out_h, out_hdot, out_drift: (m,), receive h, hdot (eq. 45) and
            hddot at nu = 0 (eq. 22); see the module docstring.
    """
    d = P[i] - P[j]
    d_jv = Jv[i] - Jv[j]
    np.einsum("mk,mkn->mn", 2.0 * d, J[i] - J[j], out=out_A)
    np.subtract(np.einsum("mk,mk->m", d, d), r * r, out=out_h)
    np.multiply(np.einsum("mk,mk->m", d, d_jv), 2.0, out=out_hdot)
    np.multiply(
        np.einsum("mk,mk->m", d, Jdot_v[i] - Jdot_v[j])
        + np.einsum("mk,mk->m", d_jv, d_jv),
        2.0,
        out=out_drift,
    )


class SelfCollisionBlock:
    """The rows of many :class:`SelfCollisionBarrier` s as one block.

    Args:
        rows: the block's rows in the filter's matrix, integer array (m,).
        i, j: per row, the indices of its two points in the kinematics.
        radius_m: per row, the sum of the radii.
    """

    def __init__(self, rows, i, j, radius_m):
        self.rows = np.asarray(rows, dtype=np.intp).reshape(-1)
        self.i = np.asarray(i, dtype=np.intp).reshape(-1)
        self.j = np.asarray(j, dtype=np.intp).reshape(-1)
        self.radius_m = np.asarray(radius_m, dtype=float).reshape(-1)
        m = self.rows.size
        if not (self.i.size == self.j.size == self.radius_m.size == m):
            raise ConfigurationError(
                f"rows, i, j and radius_m must have one entry per row; their "
                f"sizes are {m}, {self.i.size}, {self.j.size}, {self.radius_m.size}"
            )
        if np.any(self.i == self.j) or not np.all(self.radius_m > 0):
            raise ConfigurationError(
                "each row needs two different points (i != j) and radius_m > 0"
            )
        self._h = np.zeros(m)
        self._hdot = np.zeros(m)
        self._drift = np.zeros(m)
        self._A = None

    @classmethod
    def from_barriers(
        cls,
        barriers: Sequence[SelfCollisionBarrier],
        rows,
        points: list[ControlPoint],
    ) -> "SelfCollisionBlock":
        """The block of ``barriers`` at ``rows``; their points are appended to
        ``points`` (once each) and indexed in it."""
        index = []
        for b in barriers:
            for point in (b.point_a, b.point_b):
                if point not in points:
                    points.append(point)
            index.append((points.index(b.point_a), points.index(b.point_b)))
        i, j = (np.array(c, dtype=np.intp) for c in zip(*index, strict=True))
        return cls(rows, i, j, [b.radius_m for b in barriers])

    def fill(self, kin, q, v, A, h, hdot, drift) -> None:
        """Writes the block's rows of A, h, hdot and drift from ``kin``
        (stacked ``P``, ``J``, ``Jdot_v``, ``Jv``)."""
        n = A.shape[1]
        if self._A is None or self._A.shape[1] != n:
            self._A = np.zeros((self.rows.size, n))
        self_collision_rows(
            kin.P,
            kin.J,
            kin.Jdot_v,
            kin.Jv,
            self.i,
            self.j,
            self.radius_m,
            self._A,
            self._h,
            self._hdot,
            self._drift,
        )
        rows = self.rows
        A[rows] = self._A
        h[rows] = self._h
        hdot[rows] = self._hdot
        drift[rows] = self._drift
