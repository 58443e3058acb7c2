"""Prescribed-time safety filters for robot manipulators, as Drake systems.

The library (this package, robot-agnostic; see docs/api.md and
docs/architecture.md): a :class:`SafetyFilter` LeafSystem for any fully
actuated ``MultibodyPlant``, its barriers (:class:`PointBarrier` on a
:class:`ControlPoint` with a shape, :class:`JointLimitBarrier`), the gain
schedules of the PTSf and the ESf, the nominal controller and the reference,
and :func:`AddSafetyFilter` to wire the filter between a controller and a plant.

The paper's Baxter study lives in :mod:`ptsf_drake.baxter` (``ptsf.baxter``:
``Scenario``, ``simulate``, ``summarize``, ...), the tools in
:mod:`ptsf_drake.tools`, test doubles in :mod:`ptsf_drake.testing`.

Names are imported on first use (PEP 562), so ``import ptsf_drake.errors``
or a command line's ``--help`` does not load Drake.
"""

import importlib
import warnings

__version__ = "0.4.0"

_MODULE_OF = {
    "AddSafetyFilter": "wiring",
    "ApplySafetyFilterConfig": "config",
    "Barrier": "barriers",
    "BoxBarrier": "barriers",
    "CapsuleBarrier": "barriers",
    "ConfigurationError": "errors",
    "ConfigureParser": "parsing",
    "ControlPoint": "robot_terms",
    "CylinderBarrier": "barriers",
    "DisturbanceObserver": "disturbance",
    "ExponentialSchedule": "schedules",
    "FilterEngine": "engine",
    "GainSchedule": "schedules",
    "JointFriction": "friction",
    "JointLimitBarrier": "barriers",
    "LoadSafetyFilterConfig": "config",
    "MovingBarrier": "barriers",
    "MovingSphereBarrier": "barriers",
    "NonFiniteSignalError": "errors",
    "ParabolicReference": "reference",
    "PlaneBarrier": "barriers",
    "PointBarrier": "barriers",
    "PointCloudObstacle": "barriers",
    "PolytopeBarrier": "barriers",
    "ConvexPolytope": "barriers",
    "PrescribedTimeController": "nominal",
    "PrescribedTimeVelocityController": "nominal",
    "PrescribedTimeSchedule": "schedules",
    "PtsfError": "errors",
    "RobotTerms": "robot_terms",
    "SafetyFilter": "safety_filter",
    "SafetyFilterConfig": "config",
    "SafetySummary": "approaches",
    "SceneDistanceBarrier": "barriers",
    "SelfCollisionBarrier": "barriers",
    "SphereCover": "scene",
    "SphereBarrier": "barriers",
    "StaleSignalError": "errors",
    "TaskSpaceObjective": "velocity_filter",
    "UnsafeInitialStateError": "errors",
    "AddVelocitySafetyFilter": "velocity_filter",
    "VelocitySafetyFilter": "velocity_filter",
    "chain_curvature_bound": "velocity_filter",
    "TorqueLevel": "engine",
    "VelocityLevel": "engine",
    "VelocityNoise": "noise",
    "inflated": "barriers",
    "joint_limit_barriers": "barriers",
    "point_cloud_barriers": "barriers",
    "safety_summary": "approaches",
    "scene_barriers": "scene",
    "sphere_cover": "scene",
    "whole_arm_barriers": "barriers",
}

# 0.2 exported the study's names here; they now live in ptsf_drake.baxter.
_MOVED_TO_BAXTER = (
    "MakeBaxterPlant",
    "MakeStudyDiagram",
    "Scenario",
    "SimulationLog",
    "load_scenario",
    "simulate",
    "summarize",
)

_SUBPACKAGES = ("barriers", "baxter", "testing", "tools")

__all__ = ["__version__", *sorted(_MODULE_OF)]


def __getattr__(name: str):
    if name in _SUBPACKAGES:
        return importlib.import_module(f"ptsf_drake.{name}")
    if name in _MOVED_TO_BAXTER:
        warnings.warn(
            f"ptsf_drake.{name} is deprecated; use ptsf_drake.baxter.{name}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module("ptsf_drake.baxter"), name)
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'ptsf_drake' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"ptsf_drake.{module}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted([*globals(), *_MODULE_OF, *_SUBPACKAGES])
