"""Everything the controller and the filter need from the robot model, per tick.

``RobotTerms`` evaluates, on a controller-side ``MultibodyPlant`` context (so the
controller's model may differ from the simulated plant), the terms of paper
eq. 1 and the kinematics of a set of control points:

- ``M``: mass matrix; ``bias``: ``C(q, v) v + G(q) + F(v)`` (eq. 1, with
  ``G = -tau_g`` and ``F = D v`` the viscous joint damping);
- for each control point Q on a frame B: ``p`` (position in the world),
  ``J = dp/dq`` (eq. 19) and ``Jdot_v = Jdot v`` (eq. 20), all in the world;
  stacked over the N control points (in ``points`` order) as ``P`` (N, 3),
  ``J`` (N, 3, n), ``Jdot_v`` (N, 3) and ``Jv`` (N, 3), views into the
  motion matrices ``K`` (N, 3, n + 2): ``K[k] = [J_k, Jdot_k v, J_k v]``
  (``barriers/base.py``), the input of the row blocks (``barriers/blocks.py``);
  they are overwritten by the next update (``points`` gives copies).

Speed (see docs/performance.md): one call sets the state; the bias comes from
one inverse-dynamics call when gravity is the plant's only force element (it
equals ``C v - tau_g + D v`` to round-off); points on one frame share one call
each for positions, Jacobians and bias accelerations.
"""

import warnings
from dataclasses import dataclass, field

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    Frame,
    FrameIndex,
    JacobianWrtVariable,
    MultibodyForces,
)

from ptsf_drake.errors import ConfigurationError


@dataclass(frozen=True, init=False)
class ControlPoint:
    """A point Q fixed on a frame B of the plant: ``p_BQ_m`` in metres, in B.

    ``ControlPoint(frame, p_BQ=...)`` and ``point.p_BQ``, the 0.4 spellings,
    still work; the keyword warns (``DeprecationWarning``).
    """

    frame: str
    p_BQ_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __init__(
        self,
        frame: str,
        p_BQ_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        p_BQ: tuple[float, float, float] | None = None,
    ):
        if p_BQ is not None:
            warnings.warn(
                "ControlPoint(p_BQ=...) is deprecated; pass p_BQ_m (metres)",
                DeprecationWarning,
                stacklevel=2,
            )
            p_BQ_m = p_BQ
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "p_BQ_m", p_BQ_m)

    @property
    def p_BQ(self) -> tuple[float, float, float]:
        """Deprecated: ``p_BQ_m``."""
        return self.p_BQ_m


def resolve_frame(plant: MultibodyPlant, frame: str | Frame) -> Frame:
    """Returns the plant's frame named ``frame`` (or ``frame`` itself)."""
    if isinstance(frame, Frame):
        return frame
    if not plant.HasFrameNamed(frame):
        names = sorted(
            {plant.get_frame(FrameIndex(i)).name() for i in range(plant.num_frames())}
        )
        raise ConfigurationError(
            f"frame={frame!r} is not a frame of the plant; frames are: "
            + ", ".join(names)
        )
    return plant.GetFrameByName(frame)


@dataclass
class PointKinematics:
    """p, J and Jdot v of one control point, expressed in the world frame."""

    p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    J: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    Jdot_v: np.ndarray = field(default_factory=lambda: np.zeros(3))


class RobotTerms:
    """A controller-side plant context and the terms computed from it.

    Args:
        plant: a finalized ``MultibodyPlant`` (usually continuous, time_step 0).
        points: control points whose kinematics are needed.
    """

    def __init__(self, plant: MultibodyPlant, points=()):
        if not plant.is_finalized():
            raise ConfigurationError("the plant must be finalized")
        self.plant = plant
        self._control_points = tuple(points)
        self.context = plant.CreateDefaultContext()
        self.nq = plant.num_positions()
        self.nv = plant.num_velocities()
        if self.nq != self.nv:
            raise ConfigurationError(
                f"the plant has nq={self.nq} != nv={self.nv}; only plants whose "
                "positions are their velocities' integrals (revolute and "
                "prismatic joints) are supported"
            )
        B = plant.MakeActuationMatrix()
        if B.shape != (self.nv, self.nv) or abs(np.linalg.det(B)) < 1e-12:
            raise ConfigurationError(
                f"the plant must be fully actuated (actuation matrix {self.nv}x"
                f"{self.nv}, invertible); its actuation matrix is {B.shape}"
            )
        self.actuation = B
        self.actuation_inverse = np.linalg.inv(B)
        self.damping = joint_damping(plant)
        self._world = plant.world_frame()
        self._frames = [resolve_frame(plant, cp.frame) for cp in points]
        self._offsets = [
            np.asarray(cp.p_BQ_m, dtype=float).reshape(3, 1) for cp in points
        ]
        # The stacked kinematics: the motion matrices K (each K[k] a Fortran-
        # ordered 3 x (n + 2) block, so that its products match a single
        # point's bit for bit) and views into them.
        n_points, n = len(points), self.nv
        self._Kt = np.zeros((n_points, n + 2, 3))
        self.K = self._Kt.transpose(0, 2, 1)
        self.J = self.K[:, :, :n]
        self.Jdot_v = self.K[:, :, n]
        self.Jv = self.K[:, :, n + 1]
        self.P = np.zeros((n_points, 3))
        # Points on one frame: one call each for p, J and Jdot v (k points).
        groups: dict[int, list[int]] = {}
        for i, frame in enumerate(self._frames):
            groups.setdefault(int(frame.index()), []).append(i)
        self._single = n_points == 1
        if self._single:  # views of the one point's J and J v
            self._J0, self._Jv0 = self.J[0], self.Jv[0]
        # Per frame: (frame, p_BQ, index, count, origin), origin the views
        # (P[k], J[k], Jdot_v[k]) of a lone point at the frame's origin (its
        # pose's translation; views made once), else None.
        self._groups = [
            (
                self._frames[members[0]],
                np.hstack([self._offsets[i] for i in members]),
                _members_index(members),
                len(members),
                (self.P[members[0]], self.J[members[0]], self.Jdot_v[members[0]])
                if len(members) == 1 and not self._offsets[members[0]].any()
                else None,
            )
            for members in groups.values()
        ]
        # Gravity alone among the force elements: then the bias is one inverse
        # dynamics call at zero acceleration, with gravity and the joint
        # damping in the applied forces. Otherwise the explicit sum.
        self._forces = MultibodyForces(plant)
        self._zero_vdot = np.zeros(self.nv)
        self._bias_by_inverse_dynamics = plant.num_force_elements() == 1
        self._x = np.zeros(self.nq + self.nv)
        self.M = np.zeros((self.nv, self.nv))
        self.bias = np.zeros(self.nv)
        self.has_mass_matrix = False
        """Whether ``M`` is that of the state last set."""

    def __deepcopy__(self, memo):
        # Scratch data: a copy is a fresh workspace on the same plant.
        return RobotTerms(self.plant, self._control_points)

    def SetState(self, q: np.ndarray, v: np.ndarray) -> None:
        x = self._x
        x[: self.nq] = q
        x[self.nq :] = v
        self.plant.SetPositionsAndVelocities(self.context, x)

    def Update(
        self,
        q,
        v,
        *,
        dynamics: bool = True,
        kinematics: bool = True,
        bias_acceleration: bool = True,
    ):
        """Sets (q, v) and recomputes the requested terms in place.

        ``bias_acceleration=False`` skips ``Jdot v`` and sets it to 0, exact
        at v = 0 (the velocity filter's rows, evaluated at v = 0)."""
        self.SetState(q, v)
        return self._Calc(v, dynamics, kinematics, bias_acceleration)

    def UpdatePositions(self, q):
        """Sets (q, 0) and recomputes the control points' positions ``P``
        alone (bit for bit :meth:`Update`'s); J, Jdot v and J v are left as
        they were (stale)."""
        self.SetState(q, self._zero_vdot)
        self.has_mass_matrix = False
        plant, ctx, world = self.plant, self.context, self._world
        for frame, p_BQ, at, _, origin in self._groups:
            if origin is not None:  # one point, the frame's origin
                origin[0][:] = frame.CalcPoseInWorld(ctx).translation()
            else:
                self.P[at] = plant.CalcPointsPositions(ctx, frame, p_BQ, world).T
        return self

    def UpdateFromState(
        self, x: np.ndarray, *, dynamics: bool = True, kinematics: bool = True
    ):
        """Like :meth:`Update` with the state ``x = (q, v)`` in one vector."""
        self.plant.SetPositionsAndVelocities(self.context, x)
        return self._Calc(x[self.nq :], dynamics, kinematics)

    def InverseDynamicsFromState(self, x: np.ndarray, vdot: np.ndarray) -> np.ndarray:
        """Sets ``x = (q, v)`` and returns ``M(q) vdot + bias(q, v)`` (eq. 1).

        The generalized forces (before the actuation matrix) that produce the
        acceleration ``vdot``; one inverse-dynamics call when gravity is the
        plant's only force element. Does not update ``M``, ``bias`` or the
        points.
        """
        plant, ctx = self.plant, self.context
        plant.SetPositionsAndVelocities(ctx, x)
        if self._bias_by_inverse_dynamics:
            plant.CalcForceElementsContribution(ctx, self._forces)
            return plant.CalcInverseDynamics(ctx, vdot, self._forces)
        self._Calc(x[self.nq :], True, False)
        return self.M @ vdot + self.bias

    @property
    def points(self) -> list[PointKinematics]:
        """p, J and Jdot v of each control point at the state last set: copies,
        which the next ``Update`` leaves as they are (the stacked ``P``, ``J``
        and ``Jdot_v`` are overwritten in place)."""
        return [
            PointKinematics(p=p.copy(), J=J.copy(), Jdot_v=Jdot_v.copy())
            for p, J, Jdot_v in zip(self.P, self.J, self.Jdot_v, strict=True)
        ]

    def UpdateMassMatrix(self) -> None:
        """Computes M at the state last set (after ``Update(dynamics=False)``)."""
        self.M = self.plant.CalcMassMatrix(self.context)
        self.has_mass_matrix = True

    def _Calc(self, v, dynamics: bool, kinematics: bool, bias_acceleration=True):
        plant, ctx = self.plant, self.context
        self.has_mass_matrix = dynamics
        if dynamics:
            self.M = plant.CalcMassMatrix(ctx)
            if self._bias_by_inverse_dynamics:
                forces = self._forces
                plant.CalcForceElementsContribution(ctx, forces)
                self.bias = plant.CalcInverseDynamics(ctx, self._zero_vdot, forces)
            else:
                self.bias = (
                    plant.CalcBiasTerm(ctx)
                    - plant.CalcGravityGeneralizedForces(ctx)
                    + self.damping * v
                )
        if kinematics:
            kV, world = JacobianWrtVariable.kV, self._world
            if not bias_acceleration:
                self.Jdot_v[...] = 0.0
            for frame, p_BQ, at, count, origin in self._groups:
                J = plant.CalcJacobianTranslationalVelocity(
                    ctx, kV, frame, p_BQ, world, world
                )
                if bias_acceleration:
                    Jdot_v = plant.CalcBiasTranslationalAcceleration(
                        ctx, kV, frame, p_BQ, world, world
                    )
                if origin is not None:  # one point, the frame's origin
                    p_k, J_k, Jdot_v_k = origin
                    p_k[:] = frame.CalcPoseInWorld(ctx).translation()
                    J_k[:] = J
                    if bias_acceleration:
                        Jdot_v_k[:] = Jdot_v[:, 0]
                    continue
                self.P[at] = plant.CalcPointsPositions(ctx, frame, p_BQ, world).T
                self.J[at] = J.reshape(count, 3, -1)
                if bias_acceleration:
                    self.Jdot_v[at] = Jdot_v.T
            if self._single:
                np.dot(self._J0, v, out=self._Jv0)  # J v (eq. 20's J v)
            elif len(self.P):
                np.matmul(self.J, v, out=self.Jv)  # J_k v of every point at once
        return self


def _members_index(members: list[int]) -> int | slice | np.ndarray:
    """The index of a frame's points in the stacked arrays: an int for one
    point, a slice for consecutive ones (views, not copies), else an array."""
    if len(members) == 1:
        return members[0]
    if members == list(range(members[0], members[0] + len(members))):
        return slice(members[0], members[0] + len(members))
    return np.array(members)


def joint_damping(plant: MultibodyPlant) -> np.ndarray:
    """The viscous damping of every velocity of the plant's joints (N m s/rad)."""
    damping = np.zeros(plant.num_velocities())
    for index in plant.GetJointIndices():
        joint = plant.get_joint(index)
        if joint.num_velocities() > 0:
            start = joint.velocity_start()
            damping[start : start + joint.num_velocities()] = (
                joint.default_damping_vector()
            )
    return damping
