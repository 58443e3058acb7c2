"""Prescribed-time safety filters for robot manipulators, as Drake systems.

The public API (see docs/api.md): a :class:`SafetyFilter` LeafSystem for any
fully actuated ``MultibodyPlant``, its rows (:class:`PointBarrier` on a
:class:`ControlPoint` with a barrier shape, :class:`JointLimitBarrier`), the
gain schedules of the PTSf and the ESf, :func:`AddSafetyFilter` to wire it
between a controller and a plant, and the Baxter study (:class:`Scenario`,
:func:`simulate`, :func:`summarize`, ``ptsf_drake.sweep``).

Names are imported on first use (PEP 562), so ``import ptsf_drake.errors``
or a command line's ``--help`` does not load Drake.
"""

import importlib

__version__ = "0.2.0"

_MODULE_OF = {
    "AddSafetyFilter": "wiring",
    "Barrier": "barriers",
    "BoxBarrier": "barriers",
    "CapsuleBarrier": "barriers",
    "ConfigurationError": "errors",
    "ConfigureParser": "baxter",
    "ControlPoint": "robot_terms",
    "CylinderBarrier": "barriers",
    "ExponentialSchedule": "schedules",
    "GainSchedule": "schedules",
    "JointLimitBarrier": "joint_limits",
    "MakeBaxterPlant": "baxter",
    "MakeStudyDiagram": "diagram",
    "ParabolicReference": "reference",
    "PlaneBarrier": "barriers",
    "PointBarrier": "safety_filter",
    "PrescribedTimeController": "nominal",
    "PrescribedTimeSchedule": "schedules",
    "PtsfError": "errors",
    "RobotTerms": "robot_terms",
    "SafetyFilter": "safety_filter",
    "Scenario": "scenario",
    "SimulationLog": "diagram",
    "SphereBarrier": "barriers",
    "UnsafeInitialStateError": "errors",
    "inflated": "wiring",
    "joint_limit_barriers": "joint_limits",
    "load_scenario": "scenario",
    "simulate": "diagram",
    "summarize": "metrics",
    "whole_arm_barriers": "wiring",
}

__all__ = ["__version__", *sorted(_MODULE_OF)]


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'ptsf_drake' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"ptsf_drake.{module}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted([*globals(), *_MODULE_OF])
