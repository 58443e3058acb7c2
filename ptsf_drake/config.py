"""The safety filter from YAML, the Drake way: a config and its ``Apply``.

As Drake's ``VisualizationConfig`` and ``ApplyVisualizationConfig``:
:class:`SafetyFilterConfig` is plain data (dataclasses), loaded with
``pydrake.common.yaml.yaml_load_typed(schema=SafetyFilterConfig, ...)`` or,
with errors that name the field, :func:`LoadSafetyFilterConfig`;
:func:`ApplySafetyFilterConfig` adds the filter it describes to a builder
(through ``AddSafetyFilter``) between a nominal controller's torque and the
plant, and the disturbance observer when there is one. Alternatives are YAML
tags, as in Drake: ``schedule: !Ptsf {T: 3.0, c: 4.0}`` or ``!Esf {rho: 4.0}``;
``obstacles: [!SphereObstacle {...}, !PlaneObstacle {...}]``. An example:
``models/arm4_safety_filter.yaml`` (docs/api.md).
"""

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RollPitchYaw
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder, InputPort, OutputPort

from ptsf_drake.barriers import (
    Barrier,
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    PlaneBarrier,
    SphereBarrier,
    joint_limit_barriers,
    whole_arm_barriers,
)
from ptsf_drake.disturbance import DisturbanceObserver
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import (
    ExponentialSchedule,
    GainSchedule,
    PrescribedTimeSchedule,
)
from ptsf_drake.wiring import AddSafetyFilter

# ---- the schedule ------------------------------------------------------------


@dataclass
class Ptsf:
    """The prescribed-time filter's gains (eq. 12; ``PrescribedTimeSchedule``).
    ``T`` (s) has no default: the task's prescribed time must be given."""

    T: float = math.nan
    c: float = 1.2
    mu2_max: float = 6.25
    blend: float = 2.5


@dataclass
class Esf:
    """The exponential filter's gain (eq. 58; ``ExponentialSchedule``)."""

    rho: float = 4.0


# ---- the barriers ------------------------------------------------------------


@dataclass
class ControlPointConfig:
    """A point ``p_BQ_m`` fixed in the plant frame ``frame``; every obstacle
    is grown by ``radius_m`` for it (a link's radius, ``whole_arm_barriers``)."""

    frame: str = ""
    p_BQ_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    radius_m: float = 0.0


@dataclass
class SphereObstacle:
    """``SphereBarrier`` (eq. 56). ``name`` default: ``sphere<i>``."""

    center_m: list[float] = field(default_factory=list)
    radius_m: float = math.nan
    name: str = ""


@dataclass
class PlaneObstacle:
    """``PlaneBarrier`` (eq. 57): the obstacle is ``n . p < offset_m``."""

    normal: list[float] = field(default_factory=list)
    offset_m: float = math.nan
    name: str = ""


@dataclass
class BoxObstacle:
    """``BoxBarrier``: centre, half-extents, roll-pitch-yaw of the box."""

    center_m: list[float] = field(default_factory=list)
    half_extents_m: list[float] = field(default_factory=list)
    rpy_rad: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    clearance_m: float = 0.0
    smoothing_m: float = 0.01
    name: str = ""


@dataclass
class CapsuleObstacle:
    """``CapsuleBarrier``: a segment and a radius."""

    start_m: list[float] = field(default_factory=list)
    end_m: list[float] = field(default_factory=list)
    radius_m: float = math.nan
    smoothing_m: float = 0.01
    name: str = ""


@dataclass
class CylinderObstacle:
    """``CylinderBarrier``: a flat-ended cylinder on a segment."""

    start_m: list[float] = field(default_factory=list)
    end_m: list[float] = field(default_factory=list)
    radius_m: float = math.nan
    clearance_m: float = 0.0
    smoothing_m: float = 0.01
    name: str = ""


Obstacle = (
    SphereObstacle | PlaneObstacle | BoxObstacle | CapsuleObstacle | CylinderObstacle
)

#: Per obstacle config: its barrier class, the default name prefix and how
#: its fields map to the barrier's keywords (one place for a new shape).
_SHAPES: dict[type, tuple[type, str]] = {
    SphereObstacle: (SphereBarrier, "sphere"),
    PlaneObstacle: (PlaneBarrier, "plane"),
    BoxObstacle: (BoxBarrier, "box"),
    CapsuleObstacle: (CapsuleBarrier, "capsule"),
    CylinderObstacle: (CylinderBarrier, "cylinder"),
}


@dataclass
class JointLimitsConfig:
    """Lower and upper rows for each joint (``joint_limit_barriers``):
    ``margin_rad`` inside the model's limits; ``joints`` empty: every joint
    with finite limits."""

    margin_rad: float = 0.0
    joints: list[str] = field(default_factory=list)


@dataclass
class SceneBarriersConfig:
    """The rows of ``scene_barriers`` (ptsf_drake/scene.py): model instances
    by name; ``control_points`` empty: the robot's collision spheres."""

    robot_instances: list[str] = field(default_factory=list)
    control_points: list[ControlPointConfig] = field(default_factory=list)
    ignore_instances: list[str] = field(default_factory=list)
    margin_m: float = 0.0
    smoothing_m: float = 0.01
    cover_tolerance_m: float = 0.01
    bound_meshes: bool = False
    skip_unsupported: bool = False


# ---- robustness and the whole config -------------------------------------------


@dataclass
class TorqueLimitsConfig:
    """``(lower, upper)`` per actuator (N m); both empty: the model's effort
    limits, ``(-effort, effort)``."""

    lower: list[float] = field(default_factory=list)
    upper: list[float] = field(default_factory=list)


@dataclass
class DisturbanceObserverConfig:
    """A ``DisturbanceObserver`` whose estimate the filter uses: its gain L
    (1/s), one for every joint or one per joint."""

    gain_per_s: list[float] = field(default_factory=lambda: [50.0])


@dataclass
class SafetyFilterConfig:
    """Every setting of one safety filter (``SafetyFilter``, ``AddSafetyFilter``).

    The rows are every obstacle on every control point (obstacle-major), then
    the joint limits, then the scene's rows.
    """

    schedule: Ptsf | Esf = field(default_factory=Ptsf)
    control_points: list[ControlPointConfig] = field(default_factory=list)
    obstacles: list[Obstacle] = field(default_factory=list)
    joint_limits: JointLimitsConfig | None = None
    scene_barriers: SceneBarriersConfig | None = None
    margin_rad_s2: float = 0.0
    torque_limits: TorqueLimitsConfig | None = None
    disturbance_observer: DisturbanceObserverConfig | None = None
    period_s: float = 1e-3
    solver: str = "daqp"
    active_tolerance: float = 1e-6
    record_timing: bool = False


#: The QP solvers by name (``solver:``), case-insensitive.
SOLVERS = ("daqp", "osqp", "clarabel", "scs", "gurobi", "mosek")


def MakeSolver(name: str):
    """The pydrake solver instance of ``name`` (:data:`SOLVERS`)."""
    import pydrake.solvers as solvers

    classes = {
        "daqp": "DaqpSolver",
        "osqp": "OsqpSolver",
        "clarabel": "ClarabelSolver",
        "scs": "ScsSolver",
        "gurobi": "GurobiSolver",
        "mosek": "MosekSolver",
    }
    key = name.lower() if isinstance(name, str) else name
    if key not in classes:
        raise ConfigurationError(
            f"solver={name!r} is unknown; allowed: {', '.join(SOLVERS)}"
        )
    return getattr(solvers, classes[key])()


def MakeSchedule(schedule: Ptsf | Esf) -> GainSchedule:
    """The gain schedule of ``schedule`` (errors name ``schedule.<field>``)."""
    try:
        if isinstance(schedule, Esf):
            return ExponentialSchedule(rho=_number(schedule.rho, "rho"))
        if isinstance(schedule, Ptsf):
            if not math.isfinite(schedule.T):
                raise ConfigurationError(
                    f"T={schedule.T!r} must be given: the prescribed time (s)"
                )
            return PrescribedTimeSchedule(
                T=_number(schedule.T, "T"),
                c=_number(schedule.c, "c"),
                mu2_max=_number(schedule.mu2_max, "mu2_max"),
                blend=_number(schedule.blend, "blend"),
            )
    except ConfigurationError as e:
        raise ConfigurationError(f"schedule.{e}") from None
    raise ConfigurationError(
        f"schedule={schedule!r} must be a !Ptsf or an !Esf mapping"
    )


def MakeObstacleBarriers(obstacles: typing.Sequence[Obstacle]) -> list[Barrier]:
    """The barrier shapes of ``obstacles``, named ``<kind><i>`` unless named
    (``<kind>`` is sphere, plane, box, capsule or cylinder; ``i`` counts that
    kind); errors name ``obstacles[i]``."""
    shapes, counts = [], dict.fromkeys(_SHAPES.values(), 0)
    for i, spec in enumerate(obstacles):
        if type(spec) not in _SHAPES:
            raise ConfigurationError(
                f"obstacles[{i}]={spec!r} must be one of "
                f"{', '.join('!' + t.__name__ for t in _SHAPES)}"
            )
        cls, prefix = _SHAPES[type(spec)]
        kwargs = dataclasses.asdict(spec)
        name = kwargs.pop("name") or f"{prefix}{counts[(cls, prefix)]}"
        counts[(cls, prefix)] += 1
        if "rpy_rad" in kwargs:
            kwargs["R_WB"] = RollPitchYaw(kwargs.pop("rpy_rad")).ToRotationMatrix()
        try:
            shapes.append(cls(**kwargs, name=name))
        except (ConfigurationError, TypeError, ValueError) as e:
            raise ConfigurationError(f"obstacles[{i}] ({name}): {e}") from None
    names = [s.name for s in shapes]
    for name in names:
        if names.count(name) > 1:
            raise ConfigurationError(f"obstacles: the name {name!r} is used twice")
    return shapes


def _control_points(points, where: str) -> list[tuple[ControlPoint, float]]:
    out = []
    for i, cp in enumerate(points):
        label = f"{where}[{i}]"
        if not isinstance(cp.frame, str) or not cp.frame:
            raise ConfigurationError(f"{label}.frame={cp.frame!r} must be a frame name")
        _vector(cp.p_BQ_m, f"{label}.p_BQ_m", 3)
        radius = _number(cp.radius_m, f"{label}.radius_m")
        if radius < 0:
            raise ConfigurationError(f"{label}.radius_m={radius!r} must be >= 0")
        out.append((ControlPoint(frame=cp.frame, p_BQ_m=tuple(cp.p_BQ_m)), radius))
    return out


def MakeSafetyFilterBarriers(
    config: SafetyFilterConfig, plant: MultibodyPlant, scene_graph=None
) -> list:
    """The rows of ``config`` on ``plant`` (the filter's model): obstacles on
    control points, joint limits, the scene's rows (needs ``scene_graph``)."""
    shapes = MakeObstacleBarriers(config.obstacles)
    points = _control_points(config.control_points, "control_points")
    if shapes and not points:
        raise ConfigurationError(
            "control_points must not be empty when obstacles are given"
        )
    for cp, _ in points:
        if not plant.HasFrameNamed(cp.frame):
            raise ConfigurationError(
                f"control_points: the plant has no frame {cp.frame!r}"
            )
    rows: list = (
        whole_arm_barriers(
            shapes, [p for p, _ in points], radii_m=[r for _, r in points]
        )
        if shapes
        else []
    )
    if config.joint_limits is not None:
        limits = config.joint_limits
        try:
            rows += joint_limit_barriers(
                plant,
                joints=limits.joints or None,
                margin_rad=_number(limits.margin_rad, "margin_rad"),
            )
        except (ConfigurationError, RuntimeError) as e:
            raise ConfigurationError(f"joint_limits.{e}") from None
    if config.scene_barriers is not None:
        rows += _scene_rows(config.scene_barriers, plant, scene_graph)
    return rows


def _scene_rows(sc: SceneBarriersConfig, plant, scene_graph) -> list:
    if scene_graph is None:
        raise ConfigurationError(
            "scene_barriers needs the scene_graph (ApplySafetyFilterConfig's "
            "scene_graph argument)"
        )

    def instances(names, key):
        out = []
        for name in names:
            if not plant.HasModelInstanceNamed(name):
                raise ConfigurationError(
                    f"scene_barriers.{key}: the plant has no model instance {name!r}"
                )
            out.append(plant.GetModelInstanceByName(name))
        return out

    if not sc.robot_instances:
        raise ConfigurationError("scene_barriers.robot_instances must not be empty")
    points = _control_points(sc.control_points, "scene_barriers.control_points")
    try:
        return scene_barriers(
            plant,
            scene_graph,
            robot_instances=instances(sc.robot_instances, "robot_instances"),
            control_points=points or None,
            ignore_instances=instances(sc.ignore_instances, "ignore_instances"),
            margin_m=sc.margin_m,
            smoothing_m=sc.smoothing_m,
            cover_tolerance_m=sc.cover_tolerance_m,
            bound_meshes=sc.bound_meshes,
            skip_unsupported=sc.skip_unsupported,
        )
    except ConfigurationError as e:
        raise ConfigurationError(f"scene_barriers: {e}") from None


def MakeTorqueLimits(config: SafetyFilterConfig, plant: MultibodyPlant):
    """``torque_limits`` for ``SafetyFilter``: None, the given pair, or the
    model's ``(-effort, effort)`` when both lists are empty."""
    limits = config.torque_limits
    if limits is None:
        return None
    if not limits.lower and not limits.upper:
        effort = np.array(
            [
                plant.get_joint_actuator(index).effort_limit()
                for index in plant.GetJointActuatorIndices()
            ]
        )
        return -effort, effort
    return limits.lower, limits.upper


def MakeSafetyFilterOptions(config: SafetyFilterConfig, plant: MultibodyPlant) -> dict:
    """The keywords ``AddSafetyFilter`` forwards to ``SafetyFilter``."""
    return {
        "solver": MakeSolver(config.solver),
        "active_tolerance": _number(config.active_tolerance, "active_tolerance"),
        "record_timing": _flag(config.record_timing, "record_timing"),
        "margin_rad_s2": config.margin_rad_s2,
        "torque_limits": MakeTorqueLimits(config, plant),
    }


@dataclass
class SafetyFilterSystems:
    """What :func:`ApplySafetyFilterConfig` added."""

    safety_filter: SafetyFilter
    observer: DisturbanceObserver | None = None


def ApplySafetyFilterConfig(
    config: SafetyFilterConfig,
    builder: DiagramBuilder,
    plant: MultibodyPlant,
    scene_graph=None,
    *,
    nominal_torque: OutputPort,
    controller_plant: MultibodyPlant | None = None,
    state: OutputPort | None = None,
    actuation: InputPort | None = None,
    nominal_acceleration: OutputPort | None = None,
    name: str = "safety_filter",
) -> SafetyFilterSystems:
    """Adds the filter of ``config`` between ``nominal_torque`` and ``plant``.

    Through ``AddSafetyFilter`` (same ``controller_plant``, ``state``,
    ``actuation``, ``nominal_acceleration`` and ``name``): do not also connect
    your controller to the plant. With ``disturbance_observer``, a
    ``DisturbanceObserver`` on the filter's model (named ``<name>_observer``,
    sampled every ``period_s``) reads ``state`` and the safe torque, and its
    estimate goes to the filter's ``disturbance_torque``. ``scene_graph`` is
    needed for ``scene_barriers``.

    Raises:
        ConfigurationError: a value of ``config`` is out of range or names
            what the plant lacks (the message names the field).
    """
    if not isinstance(config, SafetyFilterConfig):
        raise ConfigurationError(f"config={config!r} must be a SafetyFilterConfig")
    model = controller_plant if controller_plant is not None else plant
    state = state if state is not None else plant.get_state_output_port()
    period_s = _number(config.period_s, "period_s")
    observer = None
    dhat = None
    if config.disturbance_observer is not None:
        gains = config.disturbance_observer.gain_per_s
        try:
            observer = builder.AddNamedSystem(
                f"{name}_observer",
                DisturbanceObserver(
                    plant=model,
                    gain_per_s=gains[0] if len(gains) == 1 else gains,
                    period_s=period_s,
                ),
            )
        except ConfigurationError as e:
            raise ConfigurationError(f"disturbance_observer.{e}") from None
        dhat = observer.get_disturbance_torque_output_port()
    safety_filter = AddSafetyFilter(
        builder=builder,
        plant=plant,
        nominal_torque=nominal_torque,
        barriers=MakeSafetyFilterBarriers(config, model, scene_graph),
        schedule=MakeSchedule(config.schedule),
        period_s=period_s,
        controller_plant=controller_plant,
        state=state,
        actuation=actuation,
        name=name,
        disturbance_torque=dhat,
        nominal_acceleration=nominal_acceleration,
        **MakeSafetyFilterOptions(config, model),
    )
    if observer is not None:
        builder.Connect(state, observer.get_state_input_port())
        builder.Connect(
            safety_filter.get_safe_torque_output_port(),
            observer.get_applied_torque_input_port(),
        )
    return SafetyFilterSystems(safety_filter=safety_filter, observer=observer)


# ---- loading, with errors that name the field ---------------------------------


def LoadSafetyFilterConfig(
    filename: str | Path | None = None, *, data: str | None = None
) -> SafetyFilterConfig:
    """``yaml_load_typed(schema=SafetyFilterConfig, ...)`` of a file or a
    string, after checking every key and kind against the schema.

    Raises:
        ConfigurationError: unreadable YAML, an unknown field, a value of the
            wrong kind or an unknown tag (the message gives its path, e.g.
            ``obstacles[1].radius_m``).
    """
    return LoadTypedYaml(
        SafetyFilterConfig,
        filename,
        data,
        what="safety filter config",
        needs="at least a schedule (!Ptsf or !Esf)",
    )


def LoadTypedYaml(schema, filename, data, *, what: str, needs: str):
    """``yaml_load_typed(schema=schema, ...)`` of a file or a string, after
    checking every key and kind against the schema; every failure a
    ``ConfigurationError`` naming the file (or ``what``) and the field.

    Args:
        schema: the dataclass to load.
        filename, data: one of them: a file, or the YAML text.
        what: the text's name in messages when ``data`` is given.
        needs: what an empty file is told it needs.
    """
    if (filename is None) == (data is None):
        raise ConfigurationError("give a filename or data, not both")
    where = what if data is not None else f"{str(filename)!r}"
    if data is None:
        path = Path(filename)
        if not path.is_file():
            raise ConfigurationError(f"{where} does not exist")
        data = path.read_text(encoding="utf-8")
    try:
        raw = tagged_yaml(data)
    except yaml.YAMLError as e:
        detail = " ".join(str(e).split())
        raise ConfigurationError(f"{where} cannot be read as YAML: {detail}") from None
    if raw is None:
        raise ConfigurationError(f"{where} is empty; it needs {needs}")
    try:
        CheckYamlKinds(raw, schema, "")
        return yaml_load_typed(schema=schema, data=data)
    except ConfigurationError as e:
        raise ConfigurationError(f"{where}: {e}") from None
    except (RuntimeError, ValueError, TypeError) as e:
        detail = " ".join(str(e).split())
        raise ConfigurationError(f"{where}: {detail}") from None


class _Tagged:
    """A YAML mapping with a tag (``!SphereObstacle {...}``)."""

    def __init__(self, tag: str, value):
        self.tag, self.value = tag, value


class _TaggedLoader(yaml.SafeLoader):
    """Keeps ``!Tag`` mappings as :class:`_Tagged`; refuses duplicate keys."""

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


def _construct_tagged(loader, suffix, node):
    if isinstance(node, yaml.MappingNode):
        value = loader.construct_mapping(node, deep=True)
    elif isinstance(node, yaml.SequenceNode):
        value = loader.construct_sequence(node, deep=True)
    else:
        value = loader.construct_scalar(node)
    return _Tagged(suffix, value)


_TaggedLoader.add_multi_constructor("!", _construct_tagged)


def tagged_yaml(text: str):
    """``text`` parsed as YAML, each ``!Tag`` mapping kept as a tagged value
    (for :func:`CheckYamlKinds`); duplicate keys raise ``yaml.YAMLError``."""
    return yaml.load(text, Loader=_TaggedLoader)


def CheckYamlKinds(raw, schema, path: str) -> None:
    """Raises ConfigurationError naming the first key of ``raw`` (parsed
    YAML, tags as :class:`_Tagged`) that ``schema`` does not allow: an
    unknown field, a wrong kind (number, flag, text, list, mapping) or an
    unknown tag."""
    origin = typing.get_origin(schema)
    args = typing.get_args(schema)
    label = path or "the config"
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if raw is None and type(None) in args:
            return
        if isinstance(raw, _Tagged):
            for option in options:
                if getattr(option, "__name__", None) == raw.tag:
                    return CheckYamlKinds(raw.value, option, path)
            raise ConfigurationError(
                f"{label}: the tag !{raw.tag} is unknown; allowed: "
                f"{', '.join('!' + o.__name__ for o in options)}"
            )
        if len(options) > 1 and not isinstance(raw, dict):
            raise ConfigurationError(
                f"{label}={raw!r} must be one of "
                f"{', '.join('!' + o.__name__ + ' {...}' for o in options)}"
            )
        return CheckYamlKinds(raw, options[0], path)
    if isinstance(raw, _Tagged):
        if getattr(schema, "__name__", None) != raw.tag:
            raise ConfigurationError(f"{label}: the tag !{raw.tag} is not allowed here")
        raw = raw.value
    if origin is list:
        if not isinstance(raw, list):
            raise ConfigurationError(f"{label}={raw!r} must be a list")
        for i, item in enumerate(raw):
            CheckYamlKinds(item, args[0], f"{path}[{i}]")
        return
    if dataclasses.is_dataclass(schema):
        if not isinstance(raw, dict):
            what = f"{label}={raw!r}" if path else f"the top level ({raw!r})"
            raise ConfigurationError(
                f"{what} must be a mapping of {schema.__name__} fields"
            )
        hints = typing.get_type_hints(schema)
        for key, value in raw.items():
            if key not in hints:
                raise ConfigurationError(
                    f"{path + '.' if path else ''}{key} is not a field of "
                    f"{schema.__name__} (allowed: {', '.join(hints)})"
                )
            CheckYamlKinds(value, hints[key], f"{path + '.' if path else ''}{key}")
        return
    kinds = {float: (int, float), int: (int,), bool: (bool,), str: (str,)}
    if schema in kinds:
        wrong_bool = isinstance(raw, bool) and schema is not bool
        if wrong_bool or not isinstance(raw, kinds[schema]):
            raise ConfigurationError(
                f"{label}={raw!r} must be of type {schema.__name__}"
            )


def _number(value, name: str) -> float:
    if not (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
    ):
        raise ConfigurationError(f"{name}={value!r} must be a finite number")
    return float(value)


def _flag(value, name: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigurationError(f"{name}={value!r} must be true or false")
    return value


def _vector(value, name: str, size: int) -> None:
    if not (
        isinstance(value, list | tuple)
        and len(value) == size
        and all(isinstance(x, int | float) and math.isfinite(x) for x in value)
    ):
        raise ConfigurationError(f"{name}={value!r} must be {size} finite numbers")
