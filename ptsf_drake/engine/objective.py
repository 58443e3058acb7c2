r"""The velocity filter's objective in task space: a metric from the task Jacobian.

The velocity filter's default cost is ``|v - v_nom|^2`` in joint space (or
``(v - v_nom)' W (v - v_nom)`` with diagonal weights). After a differential
IK it is the wrong metric: the IK asks for an end-effector motion, and the
joint-space projection onto a row ``b' v >= lb`` removes ``v_nom``'s
component along ``b = J_i' n`` in joint space, which in general also takes
away the hand's motion *along* the obstacle: the hand stalls in front of it,
a local minimum of the projected command (docs/velocity.md, "Arriving").

:class:`TaskSpaceObjective` is the metric

.. math::

    (v - v_{nom})' Q (v - v_{nom}),  \qquad
    Q(q) = J_E(q)' J_E(q) + \epsilon I,

with ``J_E`` the end effector's Jacobian at the filter's state (translational,
m/rad; with ``angular_weight_m > 0`` also its angular rows, times that
length), so the cost is the end effector's velocity error squared (m^2/s^2)
plus ``eps`` (m^2) times the joints'. The null space of ``J_E`` costs only
``eps``: the filter moves the arm's null space to meet the rows and keeps the
hand's commanded motion, including its motion along an obstacle. ``eps > 0``
keeps Q positive definite (the QP strictly convex), and sets how freely the
null space moves.

The QP keeps its form ``min |x - x_nom|^2`` by a change of variables, per
tick: ``Q = L L'`` (Cholesky), ``x = L' v``. A row ``b' v >= lb`` becomes
``(L^-1 b)' x >= lb``; the velocity limits and the acceleration bound, a box
in v, become the general rows ``lo <= L^-T x <= hi`` (the torque level's box
has the same form). A tick whose nominal meets every row and the box needs
no QP: its v is v_nom in any metric, and the metric is not computed
(``VelocityLevel.Nominal``).
"""

import math
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, JacobianWrtVariable
from scipy.linalg import lapack

from ptsf_drake.errors import ConfigurationError


@dataclass(frozen=True)
class TaskSpaceObjective:
    """The cost ``|J_E (v - v_nom)|^2 + eps |v - v_nom|^2`` (module
    docstring), ``J_E`` the Jacobian of ``frame``'s origin (plus ``p_EQ_m``)
    in the world, at the filter's state.

    Args:
        frame: the end effector: a frame name of the filter's plant (unique,
            or scoped ``"model::frame"``), or a Frame (looked up by its
            scoped name in the filter's plant).
        eps_m2: eps > 0 (m^2): the joints' own weight. Small: the null space
            is nearly free.
        p_EQ_m: the task point in the frame (m).
        angular_weight_m: >= 0; > 0 adds the frame's angular velocity error
            times this length (m) to the cost (the spatial Jacobian).
    """

    frame: object
    eps_m2: float = 1e-3
    p_EQ_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_weight_m: float = 0.0

    def __post_init__(self):
        for name in ("eps_m2", "angular_weight_m"):
            value = getattr(self, name)
            low_ok = value > 0 if name == "eps_m2" else value >= 0
            if not (
                isinstance(value, int | float)
                and not isinstance(value, bool)
                and math.isfinite(value)
                and low_ok
            ):
                need = "> 0" if name == "eps_m2" else ">= 0"
                raise ConfigurationError(
                    f"TaskSpaceObjective {name}={value!r} must be a finite number "
                    f"{need}"
                )
        p = np.asarray(self.p_EQ_m, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ConfigurationError(
                f"TaskSpaceObjective p_EQ_m={self.p_EQ_m!r} must be 3 finite numbers"
            )
        if not isinstance(self.frame, str | Frame):
            raise ConfigurationError(
                f"TaskSpaceObjective frame={self.frame!r} must be a frame name "
                "or a pydrake Frame"
            )

    def Bind(self, plant: MultibodyPlant) -> "TaskMetric":
        """The metric on ``plant`` (the filter's model)."""
        return TaskMetric(self, plant)


def _frame_of(plant: MultibodyPlant, frame) -> Frame:
    name = frame if isinstance(frame, str) else frame.scoped_name().to_string()
    try:
        if "::" in name:
            model, _, local = name.rpartition("::")
            return plant.GetFrameByName(local, plant.GetModelInstanceByName(model))
        return plant.GetFrameByName(name)
    except RuntimeError as e:
        raise ConfigurationError(
            f"TaskSpaceObjective frame={name!r} is not a frame of the filter's "
            f"plant ({str(e).splitlines()[0]})"
        ) from None


class TaskMetric:
    """A :class:`TaskSpaceObjective` bound to a plant: per tick, ``Q(q)`` and
    its Cholesky factor ``L`` (``Q = L L'``), and the maps of the change of
    variables ``x = L' v``."""

    def __init__(self, objective: TaskSpaceObjective, plant: MultibodyPlant):
        self.objective = objective
        self.n = n = plant.num_velocities()
        self._frame = _frame_of(plant, objective.frame)
        self._world = plant.world_frame()
        self._p = np.asarray(objective.p_EQ_m, dtype=float).reshape(3, 1)
        self._eps_eye = objective.eps_m2 * np.eye(n)
        self._w = float(objective.angular_weight_m)
        self.L = np.eye(n)
        """The tick's Cholesky factor (lower) of Q."""
        self._Linv = np.eye(n)
        self._LinvT = self._Linv.T

    def Copy(self) -> "TaskMetric":
        """A metric of its own (a workspace's: its factor changes every
        tick)."""
        copy = object.__new__(TaskMetric)
        copy.__dict__.update(self.__dict__)
        copy.L = np.eye(self.n)
        copy._Linv = np.eye(self.n)
        copy._LinvT = copy._Linv.T
        return copy

    def Jacobian(self, plant: MultibodyPlant, context) -> np.ndarray:
        """``J_E`` at ``context`` (3 x n, or 6 x n with the angular rows
        first, times ``angular_weight_m``)."""
        if self._w > 0:
            J = plant.CalcJacobianSpatialVelocity(
                context,
                JacobianWrtVariable.kV,
                self._frame,
                self._p,
                self._world,
                self._world,
            )
            J[:3] *= self._w
            return J
        return plant.CalcJacobianTranslationalVelocity(
            context,
            JacobianWrtVariable.kV,
            self._frame,
            self._p,
            self._world,
            self._world,
        )

    def Metric(self, plant: MultibodyPlant, context) -> np.ndarray:
        """``Q = J_E' J_E + eps I`` at ``context``."""
        J = self.Jacobian(plant, context)
        return J.T @ J + self._eps_eye

    def Update(self, plant: MultibodyPlant, context) -> np.ndarray:
        """Q at ``context`` factored into :attr:`L` (and ``L^-T``); returns L."""
        L, info = lapack.dpotrf(self.Metric(plant, context), lower=1, clean=1)
        if info != 0:  # eps > 0: only for a non-finite Jacobian
            raise ConfigurationError(
                f"the task-space metric is not positive definite (dpotrf info={info})"
            )
        self.L = L
        # L^-1 by forward substitution, row by row: n small numpy steps. (A
        # LAPACK triangular solve, dtrtrs, took up to 30 ms a call on a
        # loaded machine: the BLAS's threads.)
        Linv = self._Linv
        Linv[:] = 0.0
        for i in range(self.n):
            Linv[i, i] = 1.0 / L[i, i]
            if i:
                Linv[i, :i] = -(L[i, :i] @ Linv[:i, :i]) / L[i, i]
        self._LinvT = Linv.T
        return L

    def RowsToX(self, A: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``A L^-T`` (rows ``b' v`` as ``(L^-1 b)' x``) into ``out``."""
        np.matmul(A, self._LinvT, out=out)
        return out

    def ToX(self, v: np.ndarray) -> np.ndarray:
        """``x = L' v``."""
        return self.L.T @ v

    def ToV(self, x: np.ndarray) -> np.ndarray:
        """``v = L^-T x``."""
        return self._LinvT @ x

    def BoxMap(self) -> np.ndarray:
        """``L^-T``: the box ``lo <= v <= hi`` as ``lo <= L^-T x <= hi``."""
        return self._LinvT


__all__ = ["TaskMetric", "TaskSpaceObjective"]
