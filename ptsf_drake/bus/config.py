"""The guard's YAML: the filter, the robot, the bus, the time-outs.

:class:`GuardConfig` is plain data, as :class:`~ptsf_drake.config.
SafetyFilterConfig` (which it holds under ``safety_filter``); load it with
:func:`LoadGuardConfig` (errors name the field) and build the guard's core
with :func:`MakeGuardCore`. An example: ``models/panda_guard.yaml``.
"""

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.systems.framework import DiagramBuilder

from ptsf_drake.bus.guard import GuardCore
from ptsf_drake.bus.panda import PANDA_DRIVER_KD, AddPanda
from ptsf_drake.bus.velocity import (
    PANDA_ACCELERATION_LIMITS,
    PANDA_VELOCITY_LIMITS,
    VelocityEngine,
)
from ptsf_drake.config import (
    LoadTypedYaml,
    MakeSafetyFilterBarriers,
    MakeSafetyFilterOptions,
    MakeSchedule,
    MakeSolver,
    SafetyFilterConfig,
)
from ptsf_drake.engine import FilterEngine
from ptsf_drake.errors import ConfigurationError


@dataclass
class ChannelsConfig:
    """The LCM channels (drake-franka-driver's defaults for the driver's)."""

    status: str = "PANDA_STATUS"
    nominal: str = "PANDA_COMMAND_NOMINAL"
    command: str = "PANDA_COMMAND"


@dataclass
class VelocityModeConfig:
    """``mode: velocity``'s options (``VelocitySafetyFilter``'s; docs/velocity.md).

    ``limits_rad_s``: one per joint, empty for the Panda's datasheet limits;
    ``acceleration_limit_rad_s2``: one per joint or one for all, empty for
    the Panda's datasheet limits (none for another robot);
    ``curvature_bound``: lambda of the held command's margin, one per row or
    one for all; empty (the default): computed for every row from the plant
    and the row (``row_curvature_bounds``); 0: no margin, no guarantee
    between samples;
    ``obstacle_region_m``: empty, or ``[x, y, z, radius]``, a ball holding
    every moving obstacle's centre (the computed bound of a moving ball needs
    it);
    ``kinks``: ``raise`` or ``between``, for a SceneGraph row on a robot
    geometry with edges (``VelocitySafetyFilter``'s);
    ``weights``: the cost's diagonal, empty for the identity.
    """

    limits_rad_s: list[float] = field(default_factory=list)
    acceleration_limit_rad_s2: list[float] = field(default_factory=list)
    curvature_bound: list[float] = field(default_factory=list)
    obstacle_region_m: list[float] = field(default_factory=list)
    kinks: str = "raise"
    weights: list[float] = field(default_factory=list)


@dataclass
class GuardConfig:
    """Everything the guard process reads (module docstring).

    ``robot``: ``panda`` (ptsf_drake/bus/panda.py) or a model file (URDF,
    SDFormat, MuJoCo XML) whose joints are actuated. ``lcm_url``: empty for
    LCM's default (UDP multicast), ``memq://`` in one process. The period is
    ``safety_filter.period_s`` (the driver's status period). ``hold_damping``
    empty: the Panda driver's K_d; ``hold_damping_rate_per_s`` > 0: the hold
    damps every mode at that rate instead (``GuardCore``). ``log_file`` empty:
    no log. ``mode``: ``torque`` or ``velocity`` (``velocity``'s options).
    ``nominal_bound_factor``: a nominal entry beyond this many times the
    joint's limit (effort limit; velocity limit in velocity mode) is
    malformed. ``hold_on_foreign_command``: a command on the driver's channel
    that the guard did not publish is answered by the hold (it is always
    counted and raised; docs/hardware.md, Who can reach the arm).
    """

    safety_filter: SafetyFilterConfig = field(default_factory=SafetyFilterConfig)
    robot: str = "panda"
    channels: ChannelsConfig = field(default_factory=ChannelsConfig)
    lcm_url: str = ""
    stale_status_periods: int = 5
    nominal_timeout_s: float = 0.02
    hold_damping: list[float] = field(default_factory=list)
    hold_damping_rate_per_s: float = 0.0
    driver_adds_gravity: bool = True
    log_file: str = ""
    log_flush_ticks: int = 100
    mode: str = "torque"
    velocity: VelocityModeConfig = field(default_factory=VelocityModeConfig)
    nominal_bound_factor: float = 10.0
    hold_on_foreign_command: bool = False


def LoadGuardConfig(
    filename: str | Path | None = None, *, data: str | None = None
) -> GuardConfig:
    """A :class:`GuardConfig` from a file or a string.

    Raises:
        ConfigurationError: unreadable YAML, an unknown field, a value of the
            wrong kind (the message gives its path).
    """
    return LoadTypedYaml(
        GuardConfig, filename, data, what="guard config", needs="a safety_filter"
    )


def MakeRobotPlant(
    robot: str, *, time_step: float = 0.0, scene_graph: bool = False, builder=None
):
    """``(plant, scene_graph or None)`` of ``robot`` (GuardConfig.robot),
    finalized; with ``scene_graph`` its geometry is registered (for
    ``scene_barriers``), in ``builder`` if given."""
    if scene_graph:
        builder = builder if builder is not None else DiagramBuilder()
        plant, sg = AddMultibodyPlantSceneGraph(builder, time_step)
    else:
        plant, sg = MultibodyPlant(time_step), None
    if robot == "panda":
        AddPanda(plant)
    else:
        path = Path(robot)
        if not path.is_file():
            raise ConfigurationError(
                f"robot={robot!r} must be 'panda' or an existing model file"
            )
        Parser(plant).AddModels(str(path))
    plant.Finalize()
    if plant.num_actuators() != plant.num_velocities():
        raise ConfigurationError(
            f"robot={robot!r} has {plant.num_actuators()} actuators for "
            f"{plant.num_velocities()} joints: the guard needs one per joint"
        )
    return plant, sg


def _OneOrEach(values, what: str, n: int, *, positive: bool):
    """None for an empty list, a float for one value, else an array of n."""
    if not values:
        return None
    x = np.asarray(values, dtype=float)
    ok = np.all(np.isfinite(x)) and (np.all(x > 0) if positive else np.all(x >= 0))
    if x.size not in (1, n) or not ok:
        raise ConfigurationError(
            f"velocity.{what}={list(values)!r} must be one or {n} finite numbers "
            + ("> 0" if positive else ">= 0")
        )
    return float(x[0]) if x.size == 1 else x


def _VelocityOptions(config: GuardConfig, plant) -> dict:
    """``VelocitySafetyFilter``'s keywords from ``config.velocity``."""
    vc, n = config.velocity, plant.num_velocities()
    limits = vc.limits_rad_s or (
        PANDA_VELOCITY_LIMITS.tolist() if config.robot == "panda" else []
    )
    out = {}
    v_max = _OneOrEach(limits, "limits_rad_s", n, positive=True)
    if v_max is not None:
        v_max = np.broadcast_to(v_max, (n,)).astype(float)
        out["velocity_limits"] = (-v_max, v_max)
    accels = vc.acceleration_limit_rad_s2 or (
        PANDA_ACCELERATION_LIMITS.tolist() if config.robot == "panda" else []
    )
    accel = _OneOrEach(accels, "acceleration_limit_rad_s2", n, positive=True)
    if accel is not None:
        out["acceleration_limit"] = np.broadcast_to(accel, (n,)).astype(float)
    weights = _OneOrEach(vc.weights, "weights", n, positive=True)
    if weights is not None:
        out["weights"] = np.broadcast_to(weights, (n,)).astype(float)
    if vc.curvature_bound:
        x = np.asarray(vc.curvature_bound, dtype=float)
        if not (np.all(np.isfinite(x)) and np.all(x >= 0)):
            raise ConfigurationError(
                f"velocity.curvature_bound={list(vc.curvature_bound)!r} must be "
                "finite numbers >= 0 (one, or one per row)"
            )
        out["curvature_bound"] = float(x[0]) if x.size == 1 else x.tolist()
    if vc.obstacle_region_m:
        region = vc.obstacle_region_m
        if len(region) != 4:
            raise ConfigurationError(
                f"velocity.obstacle_region_m={list(region)!r} must be empty or "
                "[x, y, z, radius] (m)"
            )
        out["obstacle_region_m"] = (list(region[:3]), region[3])
    out["kinks"] = vc.kinks
    return out


def MakeGuardCore(config: GuardConfig, **kwargs) -> GuardCore:
    """The :class:`GuardCore` of ``config`` (``kwargs``: e.g. ``clock``)."""
    if not isinstance(config, GuardConfig):
        raise ConfigurationError(f"config={config!r} must be a GuardConfig")
    sf = config.safety_filter
    plant, sg = MakeRobotPlant(config.robot, scene_graph=sf.scene_barriers is not None)
    barriers = MakeSafetyFilterBarriers(sf, plant, sg)
    nominal_limits = None
    if config.mode == "velocity":
        options = _VelocityOptions(config, plant)
        if "velocity_limits" in options:
            nominal_limits = options["velocity_limits"][1]
        engine = VelocityEngine(
            plant=plant,
            barriers=barriers,
            schedule=MakeSchedule(sf.schedule),
            period_s=sf.period_s,
            solver=MakeSolver(sf.solver),
            **options,
        )
    elif config.mode == "torque":
        engine = FilterEngine(
            plant=plant,
            barriers=barriers,
            schedule=MakeSchedule(sf.schedule),
            implicit_damping_step_s=0.0,
            **MakeSafetyFilterOptions(sf, plant),
        )
    else:
        raise ConfigurationError(f"mode={config.mode!r} must be 'torque' or 'velocity'")
    kd = config.hold_damping or (
        PANDA_DRIVER_KD.tolist() if config.robot == "panda" else None
    )
    if kd is None:
        raise ConfigurationError(
            f"hold_damping must be given for robot={config.robot!r} (N m s/rad "
            "per joint)"
        )
    if isinstance(config.log_flush_ticks, bool) or config.log_flush_ticks < 1:
        raise ConfigurationError(
            f"log_flush_ticks={config.log_flush_ticks!r} must be an integer >= 1"
        )
    period = sf.period_s
    if not (isinstance(period, int | float) and math.isfinite(period)):
        raise ConfigurationError(f"safety_filter.period_s={period!r} must be > 0")
    return GuardCore(
        engine,
        period_s=period,
        stale_status_periods=config.stale_status_periods,
        nominal_timeout_s=config.nominal_timeout_s,
        hold_damping=kd,
        hold_damping_rate=config.hold_damping_rate_per_s,
        driver_adds_gravity=config.driver_adds_gravity,
        nominal_bound_factor=config.nominal_bound_factor,
        nominal_limits=nominal_limits,
        hold_on_foreign_command=config.hold_on_foreign_command,
        **kwargs,
    )
