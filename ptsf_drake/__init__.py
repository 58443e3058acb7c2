"""Prescribed-time safety filters for robot manipulators, as Drake systems.

The public API (see docs/api.md): a :class:`SafetyFilter` LeafSystem for any
fully actuated ``MultibodyPlant``, its rows (:class:`PointBarrier` on a
:class:`ControlPoint` with a barrier shape, :class:`JointLimitBarrier`), the
gain schedules of the PTSf and the ESf, :func:`AddSafetyFilter` to wire it
between a controller and a plant, and the Baxter study (:class:`Scenario`,
:func:`simulate`, :func:`summarize`, ``ptsf_drake.sweep``).
"""

__version__ = "0.2.0"

from ptsf_drake.barriers import (
    Barrier,
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    PlaneBarrier,
    SphereBarrier,
)
from ptsf_drake.baxter import ConfigureParser, MakeBaxterPlant
from ptsf_drake.diagram import MakeStudyDiagram, SimulationLog, simulate
from ptsf_drake.errors import (
    ConfigurationError,
    PtsfError,
    UnsafeInitialStateError,
)
from ptsf_drake.joint_limits import JointLimitBarrier, joint_limit_barriers
from ptsf_drake.metrics import summarize
from ptsf_drake.nominal import PrescribedTimeController
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import PointBarrier, SafetyFilter
from ptsf_drake.scenario import Scenario, load_scenario
from ptsf_drake.schedules import (
    ExponentialSchedule,
    GainSchedule,
    PrescribedTimeSchedule,
)
from ptsf_drake.wiring import AddSafetyFilter, inflated, whole_arm_barriers

__all__ = [
    "AddSafetyFilter",
    "Barrier",
    "BoxBarrier",
    "CapsuleBarrier",
    "ConfigurationError",
    "ConfigureParser",
    "ControlPoint",
    "CylinderBarrier",
    "ExponentialSchedule",
    "GainSchedule",
    "JointLimitBarrier",
    "MakeBaxterPlant",
    "MakeStudyDiagram",
    "ParabolicReference",
    "PlaneBarrier",
    "PointBarrier",
    "PrescribedTimeController",
    "PrescribedTimeSchedule",
    "PtsfError",
    "RobotTerms",
    "SafetyFilter",
    "Scenario",
    "SimulationLog",
    "SphereBarrier",
    "UnsafeInitialStateError",
    "__version__",
    "inflated",
    "joint_limit_barriers",
    "load_scenario",
    "simulate",
    "summarize",
    "whole_arm_barriers",
]
