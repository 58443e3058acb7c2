"""The paper's study: Baxter's right arm, its scenario, diagram and figures.

Built on the library (:mod:`ptsf_drake`), never the other way round:

- :mod:`~ptsf_drake.baxter.model`: the arm from ``models/`` and its frames;
- :mod:`~ptsf_drake.baxter.scenario`: the run as a YAML-loadable dataclass;
- :mod:`~ptsf_drake.baxter.diagram`: the closed loop, piece by piece;
- :mod:`~ptsf_drake.baxter.simulation`: simulating it, the per-tick log;
- :mod:`~ptsf_drake.baxter.metrics`, :mod:`~ptsf_drake.baxter.plots`: figures
  of merit and the paper's figures;
- :mod:`~ptsf_drake.baxter.visualization`: the Meshcat scene and replays;
- :mod:`~ptsf_drake.baxter.outputs`: what a run writes;
- :mod:`~ptsf_drake.baxter.compare`, :mod:`~ptsf_drake.baxter.height_study`,
  :mod:`~ptsf_drake.baxter.whole_arm`: the studies;
- :mod:`~ptsf_drake.baxter.robustness`: the real-arm targets, the
  experiment preset and the paper's claims about its experiment;
- :mod:`~ptsf_drake.baxter.velocity_study`: the study on a
  velocity-commanded arm (``--command velocity``).

Names are imported on first use (PEP 562).
"""

import importlib

_MODULE_OF = {
    "AddBaxterPlantSceneGraph": "model",
    "AddBaxterRightArm": "model",
    "AddMeasurementNoise": "diagram",
    "AddReferenceAndController": "diagram",
    "AddStudyLoggers": "diagram",
    "AddStudyPlant": "diagram",
    "AddStudySafetyFilter": "diagram",
    "AddStudyVisualization": "visualization",
    "BoxSpec": "scenario",
    "CapsuleSpec": "scenario",
    "ConnectClosedLoop": "diagram",
    "ControlPointSpec": "scenario",
    "CylinderSpec": "scenario",
    "MakeBaxterPlant": "model",
    "MakeControllerPlant": "diagram",
    "MakeStudyDiagram": "diagram",
    "MakeVelocityStudyDiagram": "velocity_study",
    "OBSTACLE_KINDS": "scenario",
    "PlaneSpec": "scenario",
    "Scenario": "scenario",
    "SimulationLog": "simulation",
    "SphereSpec": "scenario",
    "StudyDiagram": "diagram",
    "load_scenario": "scenario",
    "method_label": "scenario",
    "scenario_obstacles": "scenario",
    "simulate": "simulation",
    "simulate_velocity": "velocity_study",
    "summarize": "metrics",
    "summarize_velocity": "velocity_study",
}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'ptsf_drake.baxter' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"ptsf_drake.baxter.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted([*globals(), *_MODULE_OF])
