"""Scenarios: every number of a run, as dataclasses loadable from YAML.

The defaults reproduce the paper's Baxter study (Section V): the 6-s task from
A over the apex B down to C on the table, a sphere of radius 0.15 m in the way
and the table at z = -0.05 m, PTSf with c = 1.2 and mu2 saturated at 6.25.

Load a file with :func:`load_scenario`; unknown keys, wrong types and missing
fields are errors that name the key. Positions are in Baxter's ``base`` frame
(the world), in metres; angles in radians.

The obstacle specs (``SphereSpec``, ``PlaneSpec``, ``BoxSpec``, ``CapsuleSpec``,
``CylinderSpec``) are plain data; :data:`OBSTACLE_KINDS` is the one table of
the kinds of obstacle: the ``Scenario`` field of each, its spec, the prefix of
its names (``sphere0``), its barrier and its Drake geometry.
:func:`scenario_obstacles` lists a scenario's obstacles in that order,
:func:`config_obstacles` those of a ``SafetyFilterConfig``.

Moving obstacles (``moving_spheres``, :class:`MovingSphereSpec`) are balls
whose centre follows a path: a constant-velocity line or a piecewise cubic
through waypoints (:func:`moving_sphere_path`). The filter reads the path
from a ``TrajectorySource`` on its ``moving_sphere<i>_motion`` port.

What a context can change without a rebuild (:func:`structure_of`): the
obstacles' geometry (the filter's parameters) and the initial state.
"""

import dataclasses
import difflib
import itertools
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.geometry import Box, Capsule, Cylinder, HalfSpace, Shape, Sphere
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.trajectories import PiecewisePolynomial

from ptsf_drake.barriers import (
    Barrier,
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    MovingSphereBarrier,
    PlaneBarrier,
    SphereBarrier,
)
from ptsf_drake.config import (
    BoxObstacle,
    CapsuleObstacle,
    CheckYamlKinds,
    ControlPointConfig,
    CylinderObstacle,
    DisturbanceObserverConfig,
    Esf,
    JointLimitsConfig,
    PlaneObstacle,
    Ptsf,
    SafetyFilterConfig,
    SphereObstacle,
    TorqueLimitsConfig,
    tagged_yaml,
)
from ptsf_drake.errors import ConfigurationError

FILTERS = ("ptsf", "esf", "none")

OBSERVER_GAINS_PER_S = (20.0, 20.0, 50.0, 50.0, 300.0, 300.0, 1000.0)
"""The robust configuration's observer gains (s0 ... w2), docs/robustness.md."""
ROBUST_MARGIN_RAD_S2 = 0.02
"""The robust configuration's margin eps, docs/robustness.md."""


def method_label(
    filter_name: str, *, rho: float | None = None, c: float | None = None
) -> str:
    """The name of a run's method in tables, figures and Meshcat signs.

    ``PTSf`` (with ``c``: ``PTSf (c = 1.2)``), ``ESf (rho = 4)`` (without
    ``rho``: ``ESf``) and ``nominal, no filter``; ``c`` names the PTSf's gain
    and ``rho`` the ESf's, so a scenario's both may be passed.
    """
    if filter_name == "ptsf":
        return "PTSf" if c is None else f"PTSf (c = {c:g})"
    if filter_name == "esf":
        return "ESf" if rho is None else f"ESf (rho = {rho:g})"
    if filter_name == "none":
        return "nominal, no filter"
    raise ConfigurationError(
        f"filter={filter_name!r} is unknown; allowed: {', '.join(FILTERS)}"
    )


# Configurations of the task (inverse kinematics of the tool point with the
# gripper pointing down; the model's forward kinematics reproduce the points
# to 0.03 mm, see tests/test_reference.py).
Q_START = [-0.3975, -0.5221, 0.8921, 1.2749, -0.8152, 1.1863, -0.5399]
"""A: tool at (0.60, -0.70, 0.00) m."""
Q_APEX = [-0.1340, -0.8519, 1.0997, 1.3557, -0.6335, 1.4390, -0.1455]
"""B: tool at (0.68, -0.43, 0.20) m, reached at T/2."""
Q_GOAL = [0.4657, -0.4430, 0.8595, 1.2639, -0.8620, 1.1232, 0.2696]
"""C: tool at (0.75, -0.15, -0.05) m, on the table."""


@dataclass
class SphereSpec:
    """A spherical obstacle (``SphereBarrier``), guarded with eq. 56."""

    center_m: list[float] = field(default_factory=lambda: [0.70, -0.42, 0.23])
    radius_m: float = 0.15


@dataclass
class PlaneSpec:
    """A half-space obstacle (``PlaneBarrier``), guarded with eq. 57.

    The obstacle is ``n . p < offset_m`` with ``n = normal / |normal|`` (the
    normal need not be unit length; ``offset_m`` is the plane's distance from
    the origin along ``n``).
    """

    normal: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])
    offset_m: float = -0.05


@dataclass
class ControlPointSpec:
    """A control point (``ControlPoint``): ``p_BQ_m`` fixed in the plant frame
    ``frame``."""

    frame: str = "right_tool"
    p_BQ_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


# -- the smooth obstacle shapes of ptsf_drake.barriers.smooth --


@dataclass
class BoxSpec:
    """A box obstacle (``BoxBarrier``): centre, half-extents, roll-pitch-yaw."""

    center_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.2])
    half_extents_m: list[float] = field(default_factory=lambda: [0.1, 0.1, 0.1])
    rpy_rad: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    clearance_m: float = 0.0
    smoothing_m: float = 0.01


@dataclass
class CapsuleSpec:
    """A capsule obstacle (``CapsuleBarrier``): a segment and a radius."""

    start_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.0])
    end_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.4])
    radius_m: float = 0.05
    smoothing_m: float = 0.01


@dataclass
class CylinderSpec:
    """A flat-ended cylinder obstacle (``CylinderBarrier``)."""

    start_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.0])
    end_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.4])
    radius_m: float = 0.05
    clearance_m: float = 0.0
    smoothing_m: float = 0.01


@dataclass
class MovingSphereSpec:
    """A moving ball (``MovingSphereBarrier``): a radius and a path of its centre.

    Without waypoints (``times_s`` empty) the path is the line ``c(t) =
    start_m + velocity_m_s t`` over the run (held after ``sim_duration_s``).
    With waypoints, it passes ``positions_m[i]`` at ``times_s[i]`` (strictly
    increasing, at least two) on a shape-preserving piecewise cubic (Drake's
    ``PiecewisePolynomial.CubicShapePreserving``: no overshoot between
    waypoints, C1), at rest at the first and the last waypoint and held there
    before and after; ``start_m`` and ``velocity_m_s`` are then not used.
    """

    radius_m: float = 0.05
    start_m: list[float] = field(default_factory=lambda: [1.2, -0.34, 0.19])
    velocity_m_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    times_s: list[float] = field(default_factory=list)
    positions_m: list[list[float]] = field(default_factory=list)


MOVING_SPHERE_PREFIX = "moving_sphere"
"""Moving spheres are named ``moving_sphere0``, ``moving_sphere1``, ..."""


def moving_sphere_names(scenario: "Scenario") -> list[str]:
    """The names of the scenario's moving spheres, in list order."""
    return [f"{MOVING_SPHERE_PREFIX}{i}" for i in range(len(scenario.moving_spheres))]


def moving_sphere_path(spec: MovingSphereSpec, duration_s: float):
    """The centre's path (a 3-d ``PiecewisePolynomial``) over ``[0, duration_s]``
    for the line, over the waypoints' times otherwise.

    Its value is held outside its time span (``value(t)`` clamps the time;
    drive the filter with ``TrajectorySource(path, output_derivative_order=2,
    zero_derivatives_beyond_limits=True)``, which also zeroes the derivatives
    there).
    """
    if spec.times_s:
        return PiecewisePolynomial.CubicShapePreserving(
            np.asarray(spec.times_s, dtype=float),
            np.asarray(spec.positions_m, dtype=float).T,
            zero_end_point_derivatives=True,
        )
    start = np.asarray(spec.start_m, dtype=float)
    end = start + duration_s * np.asarray(spec.velocity_m_s, dtype=float)
    return PiecewisePolynomial.FirstOrderHold(
        [0.0, float(duration_s)], np.column_stack([start, end])
    )


def moving_sphere_barriers(scenario: "Scenario") -> list[Barrier]:
    """The scenario's moving spheres as ``MovingSphereBarrier`` s, named
    :func:`moving_sphere_names`."""
    return [
        MovingSphereBarrier(radius_m=spec.radius_m, name=name)
        for spec, name in zip(
            scenario.moving_spheres, moving_sphere_names(scenario), strict=True
        )
    ]


# -- the kinds of obstacle: one row each --


def _sphere_barrier(s: SphereSpec, name: str) -> Barrier:
    return SphereBarrier(center_m=s.center_m, radius_m=s.radius_m, name=name)


def _sphere_geometry(s: SphereSpec) -> tuple[Shape, RigidTransform]:
    return Sphere(s.radius_m), RigidTransform(np.asarray(s.center_m, dtype=float))


def _plane_barrier(s: PlaneSpec, name: str) -> Barrier:
    return PlaneBarrier(normal=s.normal, offset_m=s.offset_m, name=name)


def _plane_geometry(s: PlaneSpec) -> tuple[Shape, RigidTransform]:
    """Drake's ``HalfSpace`` (the solid is z <= 0 of its frame) on the plane."""
    n = np.asarray(s.normal, dtype=float)
    n = n / np.linalg.norm(n)
    return HalfSpace(), HalfSpace.MakePose(n, s.offset_m * n)


def _box_barrier(b: BoxSpec, name: str) -> Barrier:
    return BoxBarrier(
        center_m=b.center_m,
        half_extents_m=b.half_extents_m,
        R_WB=RollPitchYaw(b.rpy_rad).ToRotationMatrix(),
        clearance_m=b.clearance_m,
        smoothing_m=b.smoothing_m,
        name=name,
    )


def _box_geometry(b: BoxSpec) -> tuple[Shape, RigidTransform]:
    X_WB = RigidTransform(RollPitchYaw(b.rpy_rad), np.asarray(b.center_m, float))
    return Box(*(2.0 * np.asarray(b.half_extents_m, dtype=float))), X_WB


def _capsule_barrier(c: CapsuleSpec, name: str) -> Barrier:
    return CapsuleBarrier(
        start_m=c.start_m,
        end_m=c.end_m,
        radius_m=c.radius_m,
        smoothing_m=c.smoothing_m,
        name=name,
    )


def _capsule_geometry(c: CapsuleSpec) -> tuple[Shape, RigidTransform]:
    length_m, X_WG = _along(c.start_m, c.end_m)
    return Capsule(c.radius_m, length_m), X_WG


def _cylinder_barrier(c: CylinderSpec, name: str) -> Barrier:
    return CylinderBarrier(
        start_m=c.start_m,
        end_m=c.end_m,
        radius_m=c.radius_m,
        clearance_m=c.clearance_m,
        smoothing_m=c.smoothing_m,
        name=name,
    )


def _cylinder_geometry(c: CylinderSpec) -> tuple[Shape, RigidTransform]:
    length_m, X_WG = _along(c.start_m, c.end_m)
    return Cylinder(c.radius_m, length_m), X_WG


def _along(start_m, end_m) -> tuple[float, RigidTransform]:
    """The segment's length and a pose with z along it, at its middle (the
    frame of Drake's ``Capsule`` and ``Cylinder``)."""
    start, end = np.asarray(start_m, dtype=float), np.asarray(end_m, dtype=float)
    R_WG = RotationMatrix.MakeFromOneVector(end - start, 2)
    return float(np.linalg.norm(end - start)), RigidTransform(R_WG, 0.5 * (start + end))


@dataclass(frozen=True)
class ObstacleKind:
    """One kind of obstacle: where a scenario lists it and what it becomes."""

    key: str
    """The ``Scenario`` field (and YAML key) listing them: ``spheres``."""
    spec: type
    """The dataclass of one entry: ``SphereSpec``."""
    prefix: str
    """Names are the prefix and the index in the list: ``sphere0``; the
    filter's barrier labels start with them."""
    make_barrier: Callable[[typing.Any, str], Barrier]
    """``make_barrier(spec, name)``: the barrier h(p) the filter guards."""
    make_geometry: Callable[[typing.Any], tuple[Shape, RigidTransform]]
    """``make_geometry(spec)``: the obstacle as a Drake shape and its pose
    X_WG (planes: a ``HalfSpace``)."""
    complete_entries: bool
    """Must each YAML entry give every field (no meaningful defaults)?"""
    fixed_fields: tuple[str, ...] = ()
    """Fields of the spec that are not filter parameters (changing them
    needs a new diagram, :func:`structure_of`); the others are geometry."""


OBSTACLE_KINDS = (
    ObstacleKind(
        "spheres", SphereSpec, "sphere", _sphere_barrier, _sphere_geometry, True
    ),
    ObstacleKind("planes", PlaneSpec, "plane", _plane_barrier, _plane_geometry, True),
    ObstacleKind(
        "boxes", BoxSpec, "box", _box_barrier, _box_geometry, False, ("smoothing_m",)
    ),
    ObstacleKind(
        "capsules",
        CapsuleSpec,
        "capsule",
        _capsule_barrier,
        _capsule_geometry,
        False,
        ("smoothing_m",),
    ),
    ObstacleKind(
        "cylinders",
        CylinderSpec,
        "cylinder",
        _cylinder_barrier,
        _cylinder_geometry,
        False,
        ("smoothing_m",),
    ),
)
"""Every kind of obstacle, in the order the filter's rows list them."""


@dataclass(frozen=True)
class Obstacle:
    """One obstacle of a scenario: its kind, its spec and its name."""

    kind: ObstacleKind
    index: int
    """Its index in the scenario's list of that kind."""
    spec: typing.Any
    given_name: str = ""
    """A name given in a config (``ball``); empty: the kind's prefix and index."""

    @property
    def name(self) -> str:
        """``sphere0``, ``plane0``, ``box1``, ... (or :attr:`given_name`): the
        prefix of barrier labels."""
        return self.given_name or f"{self.kind.prefix}{self.index}"

    @property
    def where(self) -> str:
        """Its place in the scenario, for messages: ``spheres[0]``."""
        return f"{self.kind.key}[{self.index}]"

    def barrier(self) -> Barrier:
        """The barrier the filter guards this obstacle with, named :attr:`name`."""
        return self.kind.make_barrier(self.spec, self.name)

    def geometry(self) -> tuple[Shape, RigidTransform]:
        """The obstacle as a Drake shape and its pose in the world."""
        return self.kind.make_geometry(self.spec)


def scenario_obstacles(scenario: "Scenario") -> list[Obstacle]:
    """Every obstacle of ``scenario``, kind by kind in :data:`OBSTACLE_KINDS`
    order (spheres, planes, boxes, capsules, cylinders), each in list order."""
    return [
        Obstacle(kind=kind, index=i, spec=spec)
        for kind in OBSTACLE_KINDS
        for i, spec in enumerate(getattr(scenario, kind.key))
    ]


def make_obstacles(scenario: "Scenario") -> list[Barrier]:
    """The barriers of :func:`scenario_obstacles`, named ``sphere0``, ..."""
    return [obstacle.barrier() for obstacle in scenario_obstacles(scenario)]


@dataclass
class Scenario:
    """One closed-loop run: task, obstacles, filter, gains and simulation."""

    filter: str = "ptsf"
    """``ptsf``, ``esf`` or ``none`` (the nominal controller alone)."""
    duration_s: float = 6.0
    """T: the task duration and the PTSf's prescribed time."""
    sim_duration_s: float = 6.0
    """How long to simulate (may exceed T)."""
    time_step_s: float = 1e-3
    """The discrete plant's step."""
    control_period_s: float = 1e-3
    """Sampling period of the filter and of the controller's hold."""
    c: float = 1.2
    """PTSf gain c (eq. 12)."""
    mu2_max: float = 6.25
    """Saturation of mu2 (Section V). The paper clips there, at 0.6 T = 3.6 s
    (mu2 = (T / (T - t))^2); see ``mu2_blend``."""
    mu2_blend: float = 2.5
    """Width (mu2 units) of the C1 blend into the saturation, from ``mu2_max -
    blend/2`` to ``mu2_max + blend/2``: with the defaults from mu2 = 5 to
    7.5, that is from 3.32 s to 3.81 s (not 0.6 T). 0: the paper's hard clip
    at 3.6 s, where k0 jumps (``--mu2-blend 0``, docs/reproduction.md)."""
    rho: float = 4.0
    """ESf gain rho (eq. 58)."""
    nominal_k: float = 1.0
    """Gain k of the prescribed-time nominal controller."""
    spheres: list[SphereSpec] = field(default_factory=lambda: [SphereSpec()])
    planes: list[PlaneSpec] = field(default_factory=lambda: [PlaneSpec()])
    control_points: list[ControlPointSpec] = field(
        default_factory=lambda: [ControlPointSpec()]
    )
    """The points each obstacle is guarded on (the paper: the tool only)."""
    q_start: list[float] = field(default_factory=lambda: list(Q_START))
    q_apex: list[float] = field(default_factory=lambda: list(Q_APEX))
    q_goal: list[float] = field(default_factory=lambda: list(Q_GOAL))
    initial_offset_rad: list[float] = field(default_factory=lambda: [0.0] * 7)
    """Initial joint error q(0) - q_d(0); the initial velocity is zero."""
    initial_velocity_rad_s: list[float] = field(default_factory=lambda: [0.0] * 7)
    """Initial joint velocity v(0); non-zero values make condition (13) bind."""
    torque_saturation: bool = False
    """Clamp the plant's actuation at the model's effort limits (50/15 N m)."""
    velocity_noise_std_rad_s: float = 0.0
    """Standard deviation of white Gaussian noise added to the measured joint
    velocities (each joint, each control tick) that the controller and the
    filter see; the simulated plant and the logs keep the true state."""
    noise_seed: int = 0
    """Seed of the velocity noise: equal seeds give equal runs."""
    controller_damping_scale: float = 1.0
    """Model mismatch: the controller's model has this times the simulated
    plant's joint damping (0.7 N m s/rad); 0 ignores friction."""
    payload_kg: float = 0.0
    """A mass the simulated arm carries at the tool point."""
    controller_payload_kg: float = 0.0
    """The payload in the controller's model; model mismatch when it differs
    from ``payload_kg``."""

    # -- optional joint-limit rows in the filter's QP --
    joint_limits: bool = False
    """Add a lower and an upper joint-limit barrier for every joint."""
    joint_limit_margin_rad: float = 0.05
    """How far inside the model's joint limits those barriers sit."""
    boxes: list[BoxSpec] = field(default_factory=list)
    capsules: list[CapsuleSpec] = field(default_factory=list)
    cylinders: list[CylinderSpec] = field(default_factory=list)
    """More obstacles, guarded on every control point like the spheres."""
    moving_spheres: list[MovingSphereSpec] = field(default_factory=list)
    """Balls that move along a path (:class:`MovingSphereSpec`), guarded on
    every control point; named ``moving_sphere0``, ..."""

    # -- a real arm (docs/robustness.md); all off by default: the paper's run --
    robust: bool = False
    """The recommended configuration for a real arm: a ``DisturbanceObserver``
    (gains ``observer_gains_per_s``) whose estimate the nominal controller and
    the filter compensate, the filter's margin ``robust_margin_rad_s2`` for
    the estimation error, and the actuators' torque limits in the filter's QP
    (as ``torque_limits``)."""
    observer_gains_per_s: list[float] = field(
        default_factory=lambda: list(OBSERVER_GAINS_PER_S)
    )
    """With ``robust``: the observer gain L per joint (1/s), each in (0,
    1/control_period_s]; the default is deadbeat on w2 (docs/robustness.md)."""
    robust_margin_rad_s2: float = ROBUST_MARGIN_RAD_S2
    """With ``robust``: the filter's margin eps (rad/s^2), a bound on the
    joint-acceleration error left by the estimate (``SafetyFilter``)."""
    torque_limits: bool = False
    """The filter knows the actuators' limits (50/15 N m) and keeps its
    torque within them (``--torque-limits``; on with ``robust``)."""
    friction_nm: list[float] = field(default_factory=lambda: [0.0] * 7)
    """Unmodelled Coulomb friction on each joint of the simulated arm (N m),
    ``-F_c tanh(v / v_s)`` (``JointFriction``); no controller model has it."""
    friction_velocity_scale_rad_s: float = 0.01
    """v_s of that friction; each joint uses at least its discrete-plant floor
    ``friction.velocity_scale_floor`` (at ``q_start``; 0.9 rad/s on w2 at
    0.5 N m), below which the 1-ms plant chatters."""

    def validate(self) -> "Scenario":
        """Raises ConfigurationError naming the first value out of range."""
        if self.filter not in FILTERS:
            raise ConfigurationError(
                f"filter={self.filter!r} is unknown; allowed: {', '.join(FILTERS)}"
            )
        _check_timing_and_gains(self)
        for name in (
            "q_start",
            "q_apex",
            "q_goal",
            "initial_offset_rad",
            "initial_velocity_rad_s",
        ):
            _check_vector(getattr(self, name), name, 7)
        _check_obstacles(self)
        _check_moving_spheres(self)
        _check_control_points(self)
        _check_robustness(self)
        return self

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields changed (nested values are copied)."""
        return dataclasses.replace(copy_scenario(self), **changes)


# The gain each filter reads: a gain the chosen filter does not use is not
# checked (``--filter ptsf --rho -1`` runs the PTSf).
_FILTER_GAINS = {"ptsf": ("c",), "esf": ("rho",), "none": ()}


def _check_timing_and_gains(sc: Scenario) -> None:
    for name in (
        "duration_s",
        "sim_duration_s",
        "time_step_s",
        "control_period_s",
        *_FILTER_GAINS[sc.filter],
        "nominal_k",
        "mu2_max",
    ):
        _check_number(getattr(sc, name), name, "> 0", lambda x: x > 0)
    _check_number(sc.mu2_max, "mu2_max", ">= 1", lambda x: x >= 1)
    blend_max = 2 * (sc.mu2_max - 1)
    _check_number(
        sc.mu2_blend,
        "mu2_blend",
        f"in [0, 2 (mu2_max - 1)] = [0, {blend_max:g}]",
        lambda x: 0 <= x <= blend_max,
    )
    if sc.control_period_s >= sc.duration_s:
        raise ConfigurationError(
            f"control_period_s={sc.control_period_s!r} must be shorter "
            f"than duration_s={sc.duration_s!r}"
        )
    if sc.time_step_s > sc.control_period_s:
        raise ConfigurationError(
            f"time_step_s={sc.time_step_s!r} must not exceed "
            f"control_period_s={sc.control_period_s!r}"
        )
    if sc.sim_duration_s < sc.control_period_s:
        raise ConfigurationError(
            f"sim_duration_s={sc.sim_duration_s!r} must be at least one "
            f"control period ({sc.control_period_s!r} s)"
        )


def _check_obstacles(sc: Scenario) -> None:
    """The spheres' and planes' numbers by name, then every obstacle by
    building its barrier and geometry (their errors get the entry's place)."""
    for i, s in enumerate(sc.spheres):
        _check_vector(s.center_m, f"spheres[{i}].center_m", 3)
        _check_number(s.radius_m, f"spheres[{i}].radius_m", "> 0", lambda x: x > 0)
    for i, p in enumerate(sc.planes):
        _check_vector(p.normal, f"planes[{i}].normal", 3)
        if math.hypot(*p.normal) < 1e-12:
            raise ConfigurationError(
                f"planes[{i}].normal={p.normal!r} must be non-zero"
            )
        _check_number(p.offset_m, f"planes[{i}].offset_m", "", None)
    for obstacle in scenario_obstacles(sc):
        try:
            obstacle.barrier()
            obstacle.geometry()
        except (ConfigurationError, TypeError, ValueError) as e:
            raise ConfigurationError(f"{obstacle.where}: {e}") from None


def _check_moving_spheres(sc: Scenario) -> None:
    for i, m in enumerate(sc.moving_spheres):
        where = f"moving_spheres[{i}]"
        _check_number(m.radius_m, f"{where}.radius_m", "> 0", lambda x: x > 0)
        _check_vector(m.start_m, f"{where}.start_m", 3)
        _check_vector(m.velocity_m_s, f"{where}.velocity_m_s", 3)
        if not isinstance(m.times_s, list) or not isinstance(m.positions_m, list):
            raise ConfigurationError(f"{where}: times_s and positions_m must be lists")
        if not m.times_s and not m.positions_m:
            continue  # the line
        if len(m.times_s) < 2 or len(m.positions_m) != len(m.times_s):
            raise ConfigurationError(
                f"{where}: times_s ({len(m.times_s)}) and positions_m "
                f"({len(m.positions_m)}) must give the same number (>= 2) of "
                "waypoints"
            )
        _check_vector(m.times_s, f"{where}.times_s", len(m.times_s))
        if any(b <= a for a, b in itertools.pairwise(m.times_s)) or m.times_s[0] < 0:
            raise ConfigurationError(
                f"{where}.times_s={m.times_s!r} must be >= 0 and strictly increasing"
            )
        for k, p in enumerate(m.positions_m):
            _check_vector(p, f"{where}.positions_m[{k}]", 3)


def _check_control_points(sc: Scenario) -> None:
    if not sc.control_points and (scenario_obstacles(sc) or sc.moving_spheres):
        raise ConfigurationError("control_points must not be empty")
    for i, cp in enumerate(sc.control_points):
        if not isinstance(cp.frame, str) or not cp.frame:
            raise ConfigurationError(
                f"control_points[{i}].frame={cp.frame!r} must be a frame name"
            )
        _check_vector(cp.p_BQ_m, f"control_points[{i}].p_BQ_m", 3)


def _check_robustness(sc: Scenario) -> None:
    """Torque saturation, measurement noise and model mismatch."""
    if not isinstance(sc.torque_saturation, bool):
        raise ConfigurationError(
            f"torque_saturation={sc.torque_saturation!r} must be true or false"
        )
    _check_number(
        sc.velocity_noise_std_rad_s,
        "velocity_noise_std_rad_s",
        ">= 0",
        lambda x: x >= 0,
    )
    if (
        not isinstance(sc.noise_seed, int)
        or isinstance(sc.noise_seed, bool)
        or not 0 <= sc.noise_seed < 2**63
    ):
        raise ConfigurationError(
            f"noise_seed={sc.noise_seed!r} must be an integer in [0, 2^63)"
        )
    _check_number(
        sc.controller_damping_scale,
        "controller_damping_scale",
        ">= 0",
        lambda x: x >= 0,
    )
    for name in ("payload_kg", "controller_payload_kg"):
        _check_number(getattr(sc, name), name, ">= 0", lambda x: x >= 0)
    _check_real_arm(sc)


def _check_real_arm(sc: Scenario) -> None:
    """The robust configuration, torque limits and friction."""
    for name in ("robust", "torque_limits"):
        if not isinstance(getattr(sc, name), bool):
            raise ConfigurationError(
                f"{name}={getattr(sc, name)!r} must be true or false"
            )
    _check_vector(sc.observer_gains_per_s, "observer_gains_per_s", 7)
    fastest = 1.0 / sc.control_period_s
    for i, gain in enumerate(sc.observer_gains_per_s):
        if not 0 < gain <= fastest:
            raise ConfigurationError(
                f"observer_gains_per_s[{i}]={gain!r} must be in (0, "
                f"1/control_period_s] = (0, {fastest:g}]"
            )
    _check_number(
        sc.robust_margin_rad_s2, "robust_margin_rad_s2", ">= 0", lambda x: x >= 0
    )
    _check_vector(sc.friction_nm, "friction_nm", 7)
    for i, f in enumerate(sc.friction_nm):
        if f < 0:
            raise ConfigurationError(f"friction_nm[{i}]={f!r} must be >= 0")
    _check_number(
        sc.friction_velocity_scale_rad_s,
        "friction_velocity_scale_rad_s",
        "> 0",
        lambda x: x > 0,
    )


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _check_number(value, name: str, allowed: str, ok) -> None:
    """Raises unless ``value`` is a finite number with ``ok(value)``."""
    if not _is_number(value):
        also = f" {allowed}" if allowed else ""
        raise ConfigurationError(f"{name}={value!r} must be a finite number{also}")
    if ok is not None and not ok(value):
        raise ConfigurationError(f"{name}={value!r} must be {allowed}")


def _check_vector(value, name: str, size: int) -> None:
    if (
        not isinstance(value, list | tuple)
        or len(value) != size
        or not all(_is_number(x) for x in value)
    ):
        raise ConfigurationError(f"{name}={value!r} must be {size} finite numbers")


def copy_scenario(scenario: Scenario) -> Scenario:
    """A deep copy."""
    return yaml_load_typed(
        schema=Scenario, data=yaml_dump_typed(scenario), defaults=Scenario()
    )


def load_scenario(path: str | Path) -> Scenario:
    """Loads a YAML scenario; omitted top-level fields keep the paper's defaults.

    Every entry of ``spheres``, ``planes`` and ``control_points`` must give all
    of its fields: an obstacle has no meaningful default size or place.

    The filter may instead be one ``safety_filter:`` section, a
    :class:`~ptsf_drake.config.SafetyFilterConfig` (:func:`with_filter_config`
    says what the study can take; :data:`FILTER_FIELDS` are then not given).

    Raises:
        ConfigurationError: the file is missing, unreadable or malformed, has
            duplicate or unknown keys, wrong types or incomplete list entries,
            or a value is out of range.
    """
    path = Path(path)
    where = f"scenario file {str(path)!r}"
    if not path.is_file():
        raise ConfigurationError(f"{where} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
        tagged = tagged_yaml(text)
        if isinstance(tagged, dict) and "safety_filter" in tagged:
            return _load_with_filter_section(tagged, text, where)
        raw = yaml.load(text, Loader=_StrictLoader)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        detail = " ".join(str(e).split())
        raise ConfigurationError(f"{where} cannot be read as YAML: {detail}") from None
    scenario = _typed_scenario(raw, text, where)
    try:
        return scenario.validate()
    except ConfigurationError as e:
        raise ConfigurationError(f"{where}: {e}") from None


def _typed_scenario(raw, text: str, where: str) -> Scenario:
    """The Scenario of a parsed file ``raw`` (its ``text``), not validated."""
    if not isinstance(raw, dict):
        raise ConfigurationError(
            f"{where} must hold a mapping of scenario fields; "
            f"it holds {type(raw).__name__}"
        )
    _check_entries(raw, where)
    try:
        return yaml_load_typed(schema=Scenario, data=text, defaults=Scenario())
    except (RuntimeError, ValueError, TypeError, yaml.YAMLError) as e:
        detail = " ".join(str(e).split())
        raise ConfigurationError(f"{where}: {detail}") from None


def _load_with_filter_section(tagged: dict, text: str, where: str) -> Scenario:
    """A file whose filter is a ``safety_filter:`` section (a
    ``SafetyFilterConfig``; ``null``: no filter) instead of the flat fields."""
    section = tagged.pop("safety_filter")
    both = [key for key in FILTER_FIELDS if key in tagged]
    if both:
        raise ConfigurationError(
            f"{where}: safety_filter sets {', '.join(both)}; give them there "
            "or as top-level fields, not both"
        )
    try:
        rest = yaml.safe_dump(tagged)
    except yaml.YAMLError:
        raise ConfigurationError(
            f"{where}: YAML tags (!Name) are allowed only in safety_filter"
        ) from None
    scenario = _typed_scenario(tagged, rest, where)
    config = None
    try:
        if section is not None:
            CheckYamlKinds(section, SafetyFilterConfig, "safety_filter")
            config = yaml_load_typed(
                schema=SafetyFilterConfig, data=text, child_name="safety_filter"
            )
        return with_filter_config(scenario, config).validate()
    except ConfigurationError as e:
        raise ConfigurationError(f"{where}: {e}") from None
    except (RuntimeError, ValueError, TypeError) as e:
        detail = " ".join(str(e).split())
        raise ConfigurationError(f"{where}: safety_filter: {detail}") from None


class _StrictLoader(yaml.SafeLoader):
    """A SafeLoader that refuses duplicate keys (PyYAML keeps the last one)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _entry_schemas() -> list[tuple[str, type, bool]]:
    """(key, spec, complete) of every list of entries: the obstacle kinds and
    the control points; ``complete``: each entry must give every field."""
    kinds = [(k.key, k.spec, k.complete_entries) for k in OBSTACLE_KINDS]
    return [
        *kinds,
        ("moving_spheres", MovingSphereSpec, False),
        ("control_points", ControlPointSpec, True),
    ]


def _check_entries(raw: dict, where: str) -> None:
    """Scalar types by name, and list entries without unknown keys (and
    naming all of their fields, where every field is needed)."""
    fields = [f.name for f in dataclasses.fields(Scenario)]
    unknown = [str(name) for name in raw if name not in fields]
    if unknown:
        close = difflib.get_close_matches(unknown[0], fields, n=1)
        raise ConfigurationError(
            f"{where}: unknown scenario field(s) {', '.join(unknown)}"
            + (f" (did you mean {close[0]}?)" if close else "")
            + f"; allowed: {', '.join(fields)}, safety_filter"
        )
    _check_scalars(raw, Scenario, where, "")
    for key, schema, complete in _entry_schemas():
        entries = raw.get(key)
        if not isinstance(entries, list):
            continue  # absent (default) or a type error reported by the schema
        allowed = [f.name for f in dataclasses.fields(schema)]
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict):
                continue
            unknown = [str(name) for name in entry if name not in allowed]
            if unknown:
                raise ConfigurationError(
                    f"{where}: {key}[{i}] has unknown keys {', '.join(unknown)} "
                    f"(allowed: {', '.join(allowed)})"
                )
            missing = [name for name in allowed if name not in entry]
            if complete and missing:
                raise ConfigurationError(
                    f"{where}: {key}[{i}] is missing {', '.join(missing)} "
                    f"(each entry needs {', '.join(allowed)})"
                )
            _check_scalars(entry, schema, where, f"{key}[{i}].")


def _check_scalars(raw: dict, schema, where: str, prefix: str) -> None:
    """Names the key of a scalar of the wrong type (float, int, bool, str)."""
    kinds = {float: (int, float), int: (int,), bool: (bool,), str: (str,)}
    for name, hint in typing.get_type_hints(schema).items():
        if name not in raw or hint not in kinds:
            continue
        value = raw[name]
        wrong_bool = isinstance(value, bool) and hint is not bool
        if wrong_bool or not isinstance(value, kinds[hint]):
            raise ConfigurationError(
                f"{where}: {prefix}{name}={value!r} must be of type {hint.__name__}"
            )


def structure_of(scenario: Scenario) -> str:
    """What a built study diagram fixes: the scenario without the values a
    context sets (YAML text; equal texts, one diagram).

    Left out: every obstacle's geometry (all fields but each kind's
    ``fixed_fields``; moving spheres' radii), the filter's parameters, and
    ``initial_offset_rad`` and ``initial_velocity_rad_s``, the initial state.
    The number of obstacles of each kind is kept (it is the filter's rows).
    """
    data = dataclasses.asdict(scenario)
    for kind in OBSTACLE_KINDS:
        data[kind.key] = [
            {k: v for k, v in entry.items() if k in kind.fixed_fields}
            for entry in data[kind.key]
        ]
    for entry in data["moving_spheres"]:
        del entry["radius_m"]
    del data["initial_offset_rad"], data["initial_velocity_rad_s"]
    return yaml.safe_dump(data, sort_keys=True)


def scenario_to_dict(scenario: Scenario) -> dict:
    """The scenario as plain data (for summary.json)."""
    return dataclasses.asdict(scenario)


def save_scenario(scenario: Scenario, path: str | Path) -> None:
    Path(path).write_text(yaml_dump_typed(scenario))


# ---- the filter section as a SafetyFilterConfig (ptsf_drake/config.py) ---------

FILTER_FIELDS = (
    "filter",
    "c",
    "mu2_max",
    "mu2_blend",
    "rho",
    *(kind.key for kind in OBSTACLE_KINDS),
    "control_points",
    "joint_limits",
    "joint_limit_margin_rad",
    "robust",
    "observer_gains_per_s",
    "robust_margin_rad_s2",
    "torque_limits",
    "control_period_s",
)
"""The flat fields a ``safety_filter:`` section sets (a file gives one or the
other). ``mu2_max``, ``mu2_blend`` and ``control_period_s`` are the nominal
controller's too."""

_OBSTACLE_CONFIGS = {
    "spheres": SphereObstacle,
    "planes": PlaneObstacle,
    "boxes": BoxObstacle,
    "capsules": CapsuleObstacle,
    "cylinders": CylinderObstacle,
}


def config_obstacles(obstacles: typing.Sequence) -> list[Obstacle]:
    """The obstacles of a ``SafetyFilterConfig`` (``obstacles:``, its
    ``SphereObstacle`` s, ``BoxObstacle`` s, ...) as :class:`Obstacle` s, in
    list order, named as ``MakeObstacleBarriers`` names their barriers."""
    kinds = {_OBSTACLE_CONFIGS[k.key]: k for k in OBSTACLE_KINDS}
    counts = dict.fromkeys(kinds.values(), 0)
    out = []
    for i, spec in enumerate(obstacles):
        kind = kinds.get(type(spec))
        if kind is None:
            raise ConfigurationError(
                f"obstacles[{i}]={spec!r} must be one of "
                f"{', '.join('!' + t.__name__ for t in kinds)}"
            )
        fields = {k: v for k, v in dataclasses.asdict(spec).items() if k != "name"}
        out.append(Obstacle(kind, counts[kind], kind.spec(**fields), spec.name))
        counts[kind] += 1
    return out


def filter_config(scenario: Scenario) -> SafetyFilterConfig:
    """The scenario's filter as a :class:`~ptsf_drake.config.SafetyFilterConfig`
    (the study builds its filter from it): the schedule, the obstacles named
    as in :func:`scenario_obstacles` on every control point, the joint limits,
    and with ``robust`` the observer, the margin and the effort limits. For
    ``filter: none``, a PTSf without rows. Moving spheres stay the scenario's
    (``moving_spheres``)."""
    if scenario.filter == "esf":
        schedule = Esf(rho=scenario.rho)
    else:
        schedule = Ptsf(
            T=scenario.duration_s,
            c=scenario.c,
            mu2_max=scenario.mu2_max,
            blend=scenario.mu2_blend,
        )
    guarded = scenario.filter != "none"
    obstacles = [
        _OBSTACLE_CONFIGS[ob.kind.key](**dataclasses.asdict(ob.spec), name=ob.name)
        for ob in scenario_obstacles(scenario)
        if guarded
    ]
    robust = scenario.robust
    return SafetyFilterConfig(
        schedule=schedule,
        control_points=[
            ControlPointConfig(frame=cp.frame, p_BQ_m=list(cp.p_BQ_m))
            for cp in scenario.control_points
        ],
        obstacles=obstacles,
        joint_limits=(
            JointLimitsConfig(margin_rad=scenario.joint_limit_margin_rad)
            if guarded and scenario.joint_limits
            else None
        ),
        margin_rad_s2=scenario.robust_margin_rad_s2 if robust else 0.0,
        torque_limits=(
            TorqueLimitsConfig() if scenario.torque_limits or robust else None
        ),
        disturbance_observer=(
            DisturbanceObserverConfig(gain_per_s=list(scenario.observer_gains_per_s))
            if robust
            else None
        ),
        period_s=scenario.control_period_s,
        record_timing=True,
    )


def with_filter_config(
    scenario: Scenario, config: SafetyFilterConfig | None
) -> Scenario:
    """``scenario`` with the filter fields (:data:`FILTER_FIELDS`) set from
    ``config`` (None: ``filter: none``); the inverse of :func:`filter_config`.

    Raises:
        ConfigurationError: ``config`` asks for what the study cannot do
            (naming the field): a PTSf ``T`` other than ``duration_s`` (left
            out: ``duration_s``), named
            obstacles other than ``sphere0``, ..., a control point's
            ``radius_m``, ``scene_barriers``, chosen joints, a margin without
            the observer, explicit torque limits (the study's are the model's
            effort limits), a solver other than DAQP.
    """
    if config is None:
        return scenario.replace(filter="none")
    changes: dict = {}
    s = config.schedule
    if isinstance(s, Esf):
        changes.update(filter="esf", rho=s.rho)
    else:
        if not math.isnan(s.T) and scenario.duration_s != s.T:
            raise ConfigurationError(
                f"safety_filter.schedule.T={s.T!r} must equal duration_s="
                f"{scenario.duration_s!r} (the study's prescribed time is its "
                "task's duration)"
            )
        changes.update(filter="ptsf", c=s.c, mu2_max=s.mu2_max, mu2_blend=s.blend)
    lists: dict[str, list] = {key: [] for key in _OBSTACLE_CONFIGS}
    for i, ob in enumerate(config.obstacles):
        key = next(k for k, t in _OBSTACLE_CONFIGS.items() if isinstance(ob, t))
        kind = next(k for k in OBSTACLE_KINDS if k.key == key)
        expected = f"{kind.prefix}{len(lists[key])}"
        if ob.name not in ("", expected):
            raise ConfigurationError(
                f"safety_filter.obstacles[{i}].name={ob.name!r}: the study names "
                f"its obstacles by kind and index ({expected!r} here); leave it out"
            )
        fields = {k: v for k, v in dataclasses.asdict(ob).items() if k != "name"}
        lists[key].append(kind.spec(**fields))
    changes.update(lists)
    points = []
    for i, cp in enumerate(config.control_points):
        if cp.radius_m != 0.0:
            raise ConfigurationError(
                f"safety_filter.control_points[{i}].radius_m={cp.radius_m!r}: "
                "the study's control points have no radius (use 0)"
            )
        points.append(ControlPointSpec(frame=cp.frame, p_BQ_m=list(cp.p_BQ_m)))
    changes["control_points"] = points
    limits = config.joint_limits
    if limits is not None and limits.joints:
        raise ConfigurationError(
            f"safety_filter.joint_limits.joints={limits.joints!r}: the study "
            "guards every joint (leave joints out)"
        )
    changes["joint_limits"] = limits is not None
    if limits is not None:
        changes["joint_limit_margin_rad"] = limits.margin_rad
    if config.scene_barriers is not None:
        raise ConfigurationError(
            "safety_filter.scene_barriers: the study's obstacles are listed, "
            "not read from a scene"
        )
    if config.torque_limits is not None and (
        config.torque_limits.lower or config.torque_limits.upper
    ):
        raise ConfigurationError(
            "safety_filter.torque_limits: the study's limits are the model's "
            "effort limits (torque_limits: {})"
        )
    observer = config.disturbance_observer
    if observer is not None:
        if config.torque_limits is None:
            raise ConfigurationError(
                "safety_filter.disturbance_observer: the study's observer comes "
                "with the effort limits (robust); add torque_limits: {}"
            )
        gains = list(observer.gain_per_s)
        changes.update(
            robust=True,
            observer_gains_per_s=gains * 7 if len(gains) == 1 else gains,
            robust_margin_rad_s2=config.margin_rad_s2,
            torque_limits=False,
        )
    else:
        if config.margin_rad_s2 != 0.0:
            raise ConfigurationError(
                f"safety_filter.margin_rad_s2={config.margin_rad_s2!r}: the "
                "study's margin comes with the disturbance_observer (robust)"
            )
        changes.update(robust=False, torque_limits=config.torque_limits is not None)
    if not isinstance(config.solver, str) or config.solver.lower() != "daqp":
        raise ConfigurationError(
            f"safety_filter.solver={config.solver!r}: the study's solver is "
            "daqp (another: MakeStudyDiagram(solver=...))"
        )
    if config.active_tolerance != SafetyFilterConfig.active_tolerance:
        raise ConfigurationError(
            f"safety_filter.active_tolerance={config.active_tolerance!r}: the "
            "study uses the default"
        )
    changes["control_period_s"] = config.period_s
    return scenario.replace(**changes)
