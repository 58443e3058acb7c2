"""Putting the safety filter into an existing diagram in one call, and
building the rows of whole-arm protection (every obstacle on every point).

    your controller --tau_nom--> SafetyFilter --tau_safe--> plant actuation
                                      ^                          |
                                      +--------- state ----------+
"""

import math
from collections.abc import Sequence

from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder, InputPort, OutputPort

from ptsf_drake.barriers import (
    Barrier,
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    PlaneBarrier,
    SphereBarrier,
)
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.safety_filter import PointBarrier, SafetyFilter
from ptsf_drake.schedules import GainSchedule


def AddSafetyFilter(
    *,
    builder: DiagramBuilder,
    plant: MultibodyPlant,
    nominal_torque: OutputPort,
    barriers: Sequence,
    schedule: GainSchedule,
    period_s: float = 1e-3,
    controller_plant: MultibodyPlant | None = None,
    state: OutputPort | None = None,
    actuation: InputPort | None = None,
    name: str = "safety_filter",
) -> SafetyFilter:
    """Adds a :class:`SafetyFilter` between a controller and the plant.

    Connects ``state`` (default: ``plant.get_state_output_port()``) to the
    filter's ``state``, ``nominal_torque`` (your controller's torque output) to
    its ``nominal_torque`` and its ``safe_torque`` to ``actuation`` (default:
    ``plant.get_actuation_input_port()``). Do not also connect your
    controller to the plant.

    Args:
        builder: the builder holding ``plant`` and your controller.
        plant: the simulated (or real) plant, a ``MultibodyPlant`` in
            ``builder``; finalized.
        nominal_torque: the output port of your controller, one torque per
            actuator (for a plant whose actuation matrix is the identity, a
            generalized force such as ``InverseDynamicsController``'s).
        barriers: ``PointBarrier`` s and ``JointLimitBarrier`` s.
        schedule: ``PrescribedTimeSchedule`` (PTSf) or ``ExponentialSchedule``
            (ESf).
        period_s: the filter's sampling period (a zero-order hold).
        controller_plant: the model the filter computes with: finalized,
            fully actuated, holding only the robot (default: ``plant``
            itself, which is right when the plant holds only the robot).
        state: the port holding ``[q; v]`` of the robot (default: the plant's
            whole state).
        actuation: where the safe torque goes (default: the plant's actuation
            input port).
        name: the filter's name in the diagram.

    Returns:
        The filter, already added and connected.
    """
    dut = builder.AddNamedSystem(
        name,
        SafetyFilter(
            plant=controller_plant if controller_plant is not None else plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
        ),
    )
    builder.Connect(
        state if state is not None else plant.get_state_output_port(),
        dut.get_state_input_port(),
    )
    builder.Connect(nominal_torque, dut.get_nominal_torque_input_port())
    builder.Connect(
        dut.get_safe_torque_output_port(),
        actuation if actuation is not None else plant.get_actuation_input_port(),
    )
    return dut


def inflated(barrier: Barrier, radius_m: float) -> Barrier:
    """The same obstacle grown by ``radius_m`` (for a point standing for a link).

    A control point on a link's axis stands for a ball of the link's radius:
    keeping the point ``radius_m`` farther away keeps that ball out.
    """
    r = float(radius_m)
    if not (math.isfinite(r) and r >= 0):
        raise ConfigurationError(f"radius_m={radius_m!r} must be finite and >= 0")
    if r == 0:
        return barrier
    b = barrier
    if isinstance(b, SphereBarrier):
        return SphereBarrier(center_m=b.center_m, radius_m=b.radius_m + r, name=b.name)
    if isinstance(b, PlaneBarrier):
        return PlaneBarrier(normal=b.normal, offset_m=b.offset_m + r, name=b.name)
    if isinstance(b, CapsuleBarrier):
        return CapsuleBarrier(
            start_m=b.start_m,
            end_m=b.end_m,
            radius_m=b.radius_m + r,
            smoothing_m=b.smoothing_m,
            name=b.name,
        )
    if isinstance(b, BoxBarrier):
        return BoxBarrier(
            center_m=b.center_m,
            half_extents_m=b.half_extents_m,
            R_WB=b.R_WB,
            clearance_m=b.clearance_m + r,
            smoothing_m=b.smoothing_m,
            name=b.name,
        )
    if isinstance(b, CylinderBarrier):
        return CylinderBarrier(
            start_m=b.start_m,
            end_m=b.end_m,
            radius_m=b.radius_m,
            clearance_m=b.clearance_m + r,
            smoothing_m=b.smoothing_m,
            name=b.name,
        )
    raise ConfigurationError(f"cannot inflate {b!r}: unknown barrier type")


def whole_arm_barriers(
    obstacles: Sequence[Barrier],
    points: Sequence[ControlPoint],
    *,
    radii_m: Sequence[float] | None = None,
) -> list[PointBarrier]:
    """Every obstacle on every control point: one QP row per (obstacle, point).

    Args:
        obstacles: barrier shapes (each with a distinct ``name``).
        points: control points along the arm, e.g. elbow, forearm, wrist, tool.
        radii_m: optional, one per point: the obstacle is grown by it for
            that point (see :func:`inflated`), so a point on a link's axis
            keeps the link's surface out.

    Rows are labelled ``"<obstacle>@<frame>"`` (with ``#k`` when a frame
    holds several points) and ordered obstacle-major.
    """
    points = list(points)
    radii = [0.0] * len(points) if radii_m is None else [float(r) for r in radii_m]
    if len(radii) != len(points):
        raise ConfigurationError(
            f"radii_m has {len(radii)} entries; it needs one per point ({len(points)})"
        )
    frames = [p.frame for p in points]
    labels = [
        f"{p.frame}#{frames[:k].count(p.frame)}"
        if frames.count(p.frame) > 1
        else p.frame
        for k, p in enumerate(points)
    ]
    return [
        PointBarrier(
            barrier=inflated(shape, r), point=point, name=f"{shape.name}@{lab}"
        )
        for shape in obstacles
        for point, r, lab in zip(points, radii, labels, strict=True)
    ]
