r"""The barrier protocol: shapes h(p), and the QP row each barrier gives.

**Shapes.** A :class:`Barrier` is a C2 function h(p) of a point p in R^3 with
the safe set ``h(p) >= 0`` (paper eq. 5). It gives h, its gradient ``dh/dp``
and its Hessian ``H = d2h/dp2``, positive semidefinite (eq. 6 as corrected in
the errata: the obstacle is convex), and the signed distance to the obstacle.

**The row of a shape on a control point.** Along the motion of a control point
p(q) with Jacobian J (eq. 19) and ``Jdot v`` (eq. 20), h has the derivatives

.. math:: \dot h = \frac{\partial h}{\partial p} J v, \qquad
          \ddot h = b^T \nu + \ddot h_{drift}, \quad
          b^T = \frac{\partial h}{\partial p} J, \quad
          \ddot h_{drift} = v^T J^T H J v + \frac{\partial h}{\partial p} \dot J v

(eqs. 22, 24, 45). :meth:`Barrier.fill_row` computes them from the point's
motion matrix ``K = [J, Jdot v, J v]`` (3 x (n + 2), :func:`motion_matrix`):
one product ``dh/dp K`` gives ``b``, ``dh/dp Jdot v`` and ``hdot``. It writes
``b`` in place (into the filter's constraint matrix) and returns
``(h, hdot, hddot_drift)``, ``hddot_drift`` being ``hddot`` at ``nu = 0``. The
generic implementation uses :meth:`~Barrier.value`, :meth:`~Barrier.gradient`
and :meth:`~Barrier.hessian`: it is the reference row, and a subclass that
defines only those (and :meth:`~Barrier.distance`) works as is. A shape may
override it with a closed form (the sphere, eq. 56: H = 2 I; the plane,
eq. 57: H = 0) that must equal the generic row to round-off. A subclass that
redefines h (value, gradient or Hessian) without its own ``fill_row`` gets
the generic row back, so a parent's closed form never describes another h.

**The rows of the filter.** Each entry of ``SafetyFilter(barriers=...)`` (a
:class:`~ptsf_drake.barriers.PointBarrier`, a shape on a control point, or a
:class:`~ptsf_drake.barriers.JointLimitBarrier`) is bound once to the
filter's model::

    fill_row = barrier.bind_row(plant, points)
    h, hdot, hddot_drift = fill_row(b, q, v, P, K)   # every tick

``bind_row`` appends the control points the row needs to ``points`` (once
each: points shared by several rows are evaluated once) and returns a
function of the tick: the state ``(q, v)``, and per control point ``points[k]``
its position ``P[k]`` and motion matrix ``K[k]``. The filter stacks the rows
and adds the gains of its schedule, the same for every row::

    b' nu >= a,   a = -hddot_drift - k1 hdot - k0 h          (eq. 23, or 58)
"""

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import numpy as np

from ptsf_drake.errors import ConfigurationError

RowFunction = Callable[
    [np.ndarray, np.ndarray, np.ndarray, Sequence[np.ndarray], Sequence[np.ndarray]],
    tuple[float, float, float],
]
"""``fill_row(b, q, v, P, K) -> (h, hdot, hddot_drift)``: a row bound to a plant."""


class Barrier(ABC):
    """A C2 function h(p) whose zero super-level set is safe."""

    name: str = "barrier"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        own = vars(cls)
        if "fill_row" not in own and any(
            m in own for m in ("value", "gradient", "hessian")
        ):
            cls.fill_row = Barrier.fill_row  # a new h: the generic row

    @abstractmethod
    def value(self, p: np.ndarray) -> float:
        """h(p)."""

    @abstractmethod
    def gradient(self, p: np.ndarray) -> np.ndarray:
        """dh/dp, shape (3,)."""

    @abstractmethod
    def hessian(self, p: np.ndarray) -> np.ndarray:
        """d2h/dp2, shape (3, 3), positive semidefinite."""

    @abstractmethod
    def distance(self, p: np.ndarray) -> float:
        """Signed Euclidean distance of p to the obstacle's surface, in metres."""

    def fill_row(
        self, b: np.ndarray, p: np.ndarray, K: np.ndarray
    ) -> tuple[float, float, float]:
        """Writes ``b = dh/dp J`` (eq. 24) into ``b``; returns (h, hdot, hddot_drift).

        Args:
            b: the row to fill, shape (n,) (a row of the filter's matrix).
            p: the control point's position, shape (3,).
            K: its motion matrix ``[J, Jdot v, J v]``, shape (3, n + 2).

        ``hdot = dh/dp J v`` (eq. 45) and ``hddot_drift = v' J' H J v + dh/dp
        Jdot v``, so that ``hddot = b' nu + hddot_drift`` (eq. 22). This
        generic form evaluates :meth:`gradient`, :meth:`value` and
        :meth:`hessian`.
        """
        grad = self.gradient(p)
        h = self.value(p)
        row = grad @ K
        b[:] = row[:-2]
        jv = K[:, -1]
        return h, float(row[-1]), float(row[-2]) + float(jv @ self.hessian(p) @ jv)

    def inflated(self, radius_m: float) -> "Barrier":
        """The same obstacle grown by ``radius_m`` >= 0 (see :func:`inflated`).

        Shapes that can be grown override this; the default refuses.
        """
        raise ConfigurationError(
            f"cannot inflate {self!r}: {type(self).__name__} does not define "
            "inflated(radius_m)"
        )


def motion_matrix(
    J: np.ndarray, Jdot_v: np.ndarray, v: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """``K = [J, Jdot v, J v]`` of a control point, shape (3, n + 2).

    The input of :meth:`Barrier.fill_row`; written into ``out`` (Fortran
    order, so that each column is contiguous) when given.
    """
    n = J.shape[1]
    K = np.empty((3, n + 2), order="F") if out is None else out
    K[:, :n] = J
    K[:, n] = Jdot_v
    np.dot(J, v, out=K[:, n + 1])
    return K
