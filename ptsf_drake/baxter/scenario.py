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
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml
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


# -- the smooth obstacle shapes of ptsf_drake.barriers.smooth --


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
        for name in (
            "duration_s",
            "sim_duration_s",
            "time_step_s",
            "control_period_s",
            "c",
            "rho",
            "nominal_k",
            "mu2_max",
        ):
            _check_number(getattr(self, name), name, "> 0", lambda x: x > 0)
        _check_number(self.mu2_max, "mu2_max", ">= 1", lambda x: x >= 1)
        blend_max = 2 * (self.mu2_max - 1)
        _check_number(
            self.mu2_blend,
            "mu2_blend",
            f"in [0, 2 (mu2_max - 1)] = [0, {blend_max:g}]",
            lambda x: 0 <= x <= blend_max,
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
        if self.sim_duration_s < self.control_period_s:
            raise ConfigurationError(
                f"sim_duration_s={self.sim_duration_s!r} must be at least one "
                f"control period ({self.control_period_s!r} s)"
            )
        for name in (
            "q_start",
            "q_apex",
            "q_goal",
            "initial_offset_rad",
            "initial_velocity_rad_s",
        ):
            _check_vector(getattr(self, name), name, 7)
        for i, s in enumerate(self.spheres):
            _check_vector(s.center_m, f"spheres[{i}].center_m", 3)
            _check_number(s.radius_m, f"spheres[{i}].radius_m", "> 0", lambda x: x > 0)
        for i, p in enumerate(self.planes):
            _check_vector(p.normal, f"planes[{i}].normal", 3)
            if math.hypot(*p.normal) < 1e-12:
                raise ConfigurationError(
                    f"planes[{i}].normal={p.normal!r} must be non-zero"
                )
            _check_number(p.offset_m, f"planes[{i}].offset_m", "", None)
        if not self.control_points and (self.spheres or self.planes):
            raise ConfigurationError("control_points must not be empty")
        for i, cp in enumerate(self.control_points):
            if not isinstance(cp.frame, str) or not cp.frame:
                raise ConfigurationError(
                    f"control_points[{i}].frame={cp.frame!r} must be a frame name"
                )
            _check_vector(cp.p_BQ_m, f"control_points[{i}].p_BQ_m", 3)
        if not isinstance(self.torque_saturation, bool):
            raise ConfigurationError(
                f"torque_saturation={self.torque_saturation!r} must be true or false"
            )
        _check_number(
            self.velocity_noise_std_rad_s,
            "velocity_noise_std_rad_s",
            ">= 0",
            lambda x: x >= 0,
        )
        if (
            not isinstance(self.noise_seed, int)
            or isinstance(self.noise_seed, bool)
            or not 0 <= self.noise_seed < 2**63
        ):
            raise ConfigurationError(
                f"noise_seed={self.noise_seed!r} must be an integer in [0, 2^63)"
            )
        _check_number(
            self.controller_damping_scale,
            "controller_damping_scale",
            ">= 0",
            lambda x: x >= 0,
        )
        for name in ("payload_kg", "controller_payload_kg"):
            _check_number(getattr(self, name), name, ">= 0", lambda x: x >= 0)
        return self

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields changed (nested values are copied)."""
        return dataclasses.replace(copy_scenario(self), **changes)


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
        raw = yaml.load(text, Loader=_StrictLoader)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        detail = " ".join(str(e).split())
        raise ConfigurationError(f"{where} cannot be read as YAML: {detail}") from None
    if not isinstance(raw, dict):
        raise ConfigurationError(
            f"{where} must hold a mapping of scenario fields; "
            f"it holds {type(raw).__name__}"
        )
    _check_entries(raw, where)
    try:
        scenario = yaml_load_typed(schema=Scenario, data=text, defaults=Scenario())
    except (RuntimeError, ValueError, TypeError, yaml.YAMLError) as e:
        detail = " ".join(str(e).split())
        raise ConfigurationError(f"{where}: {detail}") from None
    try:
        return scenario.validate()
    except ConfigurationError as e:
        raise ConfigurationError(f"{where}: {e}") from None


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


_ENTRY_SCHEMAS = {"spheres": Sphere, "planes": Plane, "control_points": Point}


def _check_entries(raw: dict, where: str) -> None:
    """Scalar types by name, and every list entry naming all of its fields."""
    _check_scalars(raw, Scenario, where, "")
    for key, schema in _ENTRY_SCHEMAS.items():
        entries = raw.get(key)
        if not isinstance(entries, list):
            continue  # absent (default) or a type error reported by the schema
        needed = [f.name for f in dataclasses.fields(schema)]
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict):
                continue
            unknown = [str(name) for name in entry if name not in needed]
            if unknown:
                raise ConfigurationError(
                    f"{where}: {key}[{i}] has unknown keys {', '.join(unknown)} "
                    f"(allowed: {', '.join(needed)})"
                )
            missing = [name for name in needed if name not in entry]
            if missing:
                raise ConfigurationError(
                    f"{where}: {key}[{i}] is missing {', '.join(missing)} "
                    f"(each entry needs {', '.join(needed)})"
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


def scenario_to_dict(scenario: Scenario) -> dict:
    """The scenario as plain data (for summary.json)."""
    return dataclasses.asdict(scenario)


def save_scenario(scenario: Scenario, path: str | Path) -> None:
    Path(path).write_text(yaml_dump_typed(scenario))
