"""Scenarios: every number of a run, as dataclasses loadable from YAML.

The defaults reproduce the paper's Baxter study (Section V): the 6-s task from
A over the apex B down to C on the table, a sphere of radius 0.15 m in the way
and the table at z = -0.05 m, PTSf with c = 1.2 and mu2 saturated at 6.25.

Load a file with :func:`load_scenario`; unknown keys, wrong types and missing
fields are errors that name the key. Positions are in Baxter's ``base`` frame
(the world), in metres; angles in radians.
"""

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from ptsf_drake.errors import ConfigurationError

FILTERS = ("ptsf", "esf", "none")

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
class Sphere:
    """A spherical obstacle, guarded with eq. 56."""

    center_m: list[float] = field(default_factory=lambda: [0.70, -0.42, 0.23])
    radius_m: float = 0.15


@dataclass
class Plane:
    """A half-space obstacle ``normal . p < offset_m``, guarded with eq. 57."""

    normal: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])
    offset_m: float = -0.05


@dataclass
class Point:
    """A control point: ``p_BQ_m`` fixed in the plant frame ``frame``."""

    frame: str = "right_tool"
    p_BQ_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


# -- reuse (issue 7): the smooth obstacle shapes of barriers.py --


@dataclass
class Box:
    """A box obstacle (``BoxBarrier``): centre, half-extents, roll-pitch-yaw."""

    center_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.2])
    half_extents_m: list[float] = field(default_factory=lambda: [0.1, 0.1, 0.1])
    rpy_rad: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    clearance_m: float = 0.0
    smoothing_m: float = 0.01


@dataclass
class Capsule:
    """A capsule obstacle (``CapsuleBarrier``): a segment and a radius."""

    start_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.0])
    end_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.4])
    radius_m: float = 0.05
    smoothing_m: float = 0.01


@dataclass
class Cylinder:
    """A flat-ended cylinder obstacle (``CylinderBarrier``)."""

    start_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.0])
    end_m: list[float] = field(default_factory=lambda: [0.7, -0.4, 0.4])
    radius_m: float = 0.05
    clearance_m: float = 0.0
    smoothing_m: float = 0.01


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
    """Saturation of mu2 (Section V), reached at 0.6 T."""
    mu2_blend: float = 2.5
    """Width (mu2 units) of the C1 blend into the saturation; 0: hard clip."""
    rho: float = 4.0
    """ESf gain rho (eq. 58)."""
    nominal_k: float = 1.0
    """Gain k of the prescribed-time nominal controller."""
    spheres: list[Sphere] = field(default_factory=lambda: [Sphere()])
    planes: list[Plane] = field(default_factory=lambda: [Plane()])
    control_points: list[Point] = field(default_factory=lambda: [Point()])
    """The points each obstacle is guarded on (the paper: the tool only)."""
    q_start: list[float] = field(default_factory=lambda: list(Q_START))
    q_apex: list[float] = field(default_factory=lambda: list(Q_APEX))
    q_goal: list[float] = field(default_factory=lambda: list(Q_GOAL))
    initial_offset_rad: list[float] = field(default_factory=lambda: [0.0] * 7)
    """Initial joint error q(0) - q_d(0); the initial velocity is zero."""
    torque_saturation: bool = False
    """Clamp the plant's actuation at the model's effort limits (50/15 N m)."""

    # -- reuse (issue 7): optional joint-limit rows in the filter's QP --
    joint_limits: bool = False
    """Add a lower and an upper joint-limit barrier for every joint."""
    joint_limit_margin_rad: float = 0.05
    """How far inside the model's joint limits those barriers sit."""
    boxes: list[Box] = field(default_factory=list)
    capsules: list[Capsule] = field(default_factory=list)
    cylinders: list[Cylinder] = field(default_factory=list)
    """More obstacles, guarded on every control point like the spheres."""

    def validate(self) -> "Scenario":
        """Raises ConfigurationError naming the first value out of range."""
        if self.filter not in FILTERS:
            raise ConfigurationError(
                f"filter={self.filter!r} is unknown; allowed: {', '.join(FILTERS)}"
            )
        for name in ("duration_s", "sim_duration_s", "time_step_s",
                     "control_period_s", "c", "rho", "nominal_k", "mu2_max"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ConfigurationError(f"{name}={value!r} must be a finite number")
            if value <= 0:
                raise ConfigurationError(f"{name}={value!r} must be > 0")
        if self.mu2_max < 1:
            raise ConfigurationError(f"mu2_max={self.mu2_max!r} must be >= 1")
        if not (0 <= self.mu2_blend <= 2 * (self.mu2_max - 1)):
            raise ConfigurationError(
                f"mu2_blend={self.mu2_blend!r} must be in [0, 2 (mu2_max - 1)]"
            )
        if self.control_period_s >= self.duration_s:
            raise ConfigurationError(
                f"control_period_s={self.control_period_s!r} must be shorter "
                f"than duration_s={self.duration_s!r}"
            )
        if self.time_step_s > self.control_period_s:
            raise ConfigurationError(
                f"time_step_s={self.time_step_s!r} must not exceed "
                f"control_period_s={self.control_period_s!r}"
            )
        for name in ("q_start", "q_apex", "q_goal", "initial_offset_rad"):
            _check_vector(getattr(self, name), name, 7)
        for i, s in enumerate(self.spheres):
            _check_vector(s.center_m, f"spheres[{i}].center_m", 3)
            if not (math.isfinite(s.radius_m) and s.radius_m > 0):
                raise ConfigurationError(
                    f"spheres[{i}].radius_m={s.radius_m!r} must be > 0"
                )
        for i, p in enumerate(self.planes):
            _check_vector(p.normal, f"planes[{i}].normal", 3)
            if not math.isfinite(p.offset_m):
                raise ConfigurationError(
                    f"planes[{i}].offset_m={p.offset_m!r} must be finite"
                )
        if not self.control_points and (self.spheres or self.planes):
            raise ConfigurationError("control_points must not be empty")
        for i, cp in enumerate(self.control_points):
            _check_vector(cp.p_BQ_m, f"control_points[{i}].p_BQ_m", 3)
        return self

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields changed (nested values are copied)."""
        return dataclasses.replace(copy_scenario(self), **changes)


def _check_vector(value, name: str, size: int) -> None:
    if len(value) != size or not all(
        isinstance(x, int | float) and math.isfinite(x) for x in value
    ):
        raise ConfigurationError(f"{name}={value!r} must be {size} finite numbers")


def copy_scenario(scenario: Scenario) -> Scenario:
    """A deep copy."""
    return yaml_load_typed(
        schema=Scenario, data=yaml_dump_typed(scenario), defaults=Scenario()
    )


def load_scenario(path: str | Path) -> Scenario:
    """Loads a YAML scenario; omitted fields keep the paper's defaults.

    Raises:
        ConfigurationError: the file is missing, malformed, has unknown keys or
            wrong types, or a value is out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigurationError(f"scenario file {str(path)!r} does not exist")
    try:
        scenario = yaml_load_typed(
            schema=Scenario, filename=str(path), defaults=Scenario()
        )
    except RuntimeError as e:
        raise ConfigurationError(f"scenario file {str(path)!r}: {e}") from None
    return scenario.validate()


def scenario_to_dict(scenario: Scenario) -> dict:
    """The scenario as plain data (for summary.json)."""
    return dataclasses.asdict(scenario)


def save_scenario(scenario: Scenario, path: str | Path) -> None:
    Path(path).write_text(yaml_dump_typed(scenario))
