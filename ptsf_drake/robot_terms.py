"""Everything the controller and the filter need from the robot model, per tick.

``RobotTerms`` evaluates, on a controller-side ``MultibodyPlant`` context (so the
controller's model may differ from the simulated plant), the terms of paper
eq. 1 and the kinematics of a set of control points:

- ``M``: mass matrix; ``bias``: ``C(q, v) v + G(q) + F(v)`` (eq. 1, with
  ``G = -tau_g`` and ``F = D v`` the viscous joint damping);
- for each control point Q on a frame B: ``p`` (position in the world),
  ``J = dp/dq`` (eq. 19) and ``Jdot_v = Jdot v`` (eq. 20), all in the world.
"""

from dataclasses import dataclass, field

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, FrameIndex, JacobianWrtVariable

from ptsf_drake.errors import ConfigurationError


@dataclass(frozen=True)
class ControlPoint:
    """A point Q fixed on a frame B of the plant: ``p_BQ`` in metres, in B."""

    frame: str = "right_tool"
    p_BQ: tuple[float, float, float] = (0.0, 0.0, 0.0)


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
        self.damping = _joint_damping(plant)
        self._world = plant.world_frame()
        self._frames = [resolve_frame(plant, cp.frame) for cp in points]
        self._offsets = [
            np.asarray(cp.p_BQ, dtype=float).reshape(3, 1) for cp in points
        ]
        self.points = [PointKinematics() for _ in points]
        self.M = np.zeros((self.nv, self.nv))
        self.bias = np.zeros(self.nv)

    def __deepcopy__(self, memo):
        # Scratch data: a copy is a fresh workspace on the same plant.
        return RobotTerms(self.plant, self._control_points)

    def SetState(self, q: np.ndarray, v: np.ndarray) -> None:
        self.plant.SetPositions(self.context, q)
        self.plant.SetVelocities(self.context, v)

    def Update(self, q, v, *, dynamics: bool = True, kinematics: bool = True):
        """Sets (q, v) and recomputes the requested terms in place."""
        self.SetState(q, v)
        plant, ctx = self.plant, self.context
        if dynamics:
            self.M = plant.CalcMassMatrix(ctx)
            self.bias = (
                plant.CalcBiasTerm(ctx)
                - plant.CalcGravityGeneralizedForces(ctx)
                + self.damping * v
            )
        if kinematics:
            kV, world = JacobianWrtVariable.kV, self._world
            for frame, p_BQ, out in zip(
                self._frames, self._offsets, self.points, strict=True
            ):
                out.p = plant.CalcPointsPositions(ctx, frame, p_BQ, world)[:, 0]
                out.J = plant.CalcJacobianTranslationalVelocity(
                    ctx, kV, frame, p_BQ, world, world
                )
                out.Jdot_v = plant.CalcBiasTranslationalAcceleration(
                    ctx, kV, frame, p_BQ, world, world
                )[:, 0]
        return self


def _joint_damping(plant: MultibodyPlant) -> np.ndarray:
    damping = np.zeros(plant.num_velocities())
    for index in plant.GetJointIndices():
        joint = plant.get_joint(index)
        if joint.num_velocities() > 0:
            start = joint.velocity_start()
            damping[start : start + joint.num_velocities()] = (
                joint.default_damping_vector()
            )
    return damping
