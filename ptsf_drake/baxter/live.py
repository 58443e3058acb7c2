"""A run of the study simulated live in Meshcat, at real time, and recorded.

``python -m ptsf_drake.run --meshcat`` calls :func:`simulate_live`: the
study's diagram with a ``MeshcatVisualizer`` in it
(:func:`~ptsf_drake.baxter.meshcat_scene.AddStudyVisualization`), simulated
at a target real-time rate (1: as fast as the wall clock), the browser
following the arm, the filter's activity and the h bars as they are computed,
and everything recorded into the Meshcat animation at the same time, so the
run's ``replay.html`` is written at the end without a second pass.

The visualizers only publish: the log is the one :func:`simulate` writes
without them (tests/test_interactive.py compares them).
"""

from collections.abc import Callable
from dataclasses import dataclass

from pydrake.geometry import Meshcat

from ptsf_drake.baxter.diagram import MakeStudyDiagram
from ptsf_drake.baxter.meshcat_scene import StudyScene
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import SimulationLog, simulate
from ptsf_drake.errors import ConfigurationError


@dataclass
class LiveRun:
    """What :func:`simulate_live` returns."""

    log: SimulationLog
    replay_html: str
    """The recording as a standalone page (``Meshcat.StaticHtml()``)."""
    realtime_rate: float
    """Achieved: simulated time / wall time of the simulation."""


def simulate_live(
    scenario: Scenario,
    meshcat: Meshcat,
    *,
    realtime_rate: float = 1.0,
    progress: Callable[[float], None] | None = None,
) -> LiveRun:
    """Simulates ``scenario`` live in ``meshcat`` and records it.

    Args:
        scenario: the run.
        meshcat: where to show it; its scene under ``/ptsf`` and its previous
            recording are replaced.
        realtime_rate: the simulator's target rate (> 0; 1: real time).
        progress: as in :func:`~ptsf_drake.baxter.simulation.simulate`.
    """
    if not realtime_rate > 0:
        raise ConfigurationError(f"realtime_rate={realtime_rate!r} must be > 0")
    meshcat.Delete("/ptsf")
    meshcat.DeleteRecording()
    study = MakeStudyDiagram(scenario, meshcat=meshcat)
    visualizer = study.diagram.GetSubsystemByName("meshcat_visualizer")
    visualizer.StartRecording(set_transforms_while_recording=True)
    log = simulate(study=study, realtime_rate=realtime_rate, progress=progress)
    visualizer.StopRecording()
    # The actual tool path, growing with the replay (drawn once it is known).
    scene = StudyScene(
        meshcat=meshcat, scenario=study.scenario, barrier_labels=log.barrier_names
    )
    scene.SetActualPath(log.t, log.p_tool, recording=True)
    animation = visualizer.get_mutable_recording()
    animation.set_autoplay(True)  # replay.html plays on opening
    animation.set_clamp_when_finished(True)
    visualizer.PublishRecording()
    return LiveRun(
        log=log,
        replay_html=meshcat.StaticHtml(),
        realtime_rate=float(log.t[-1] / log.wall_time_s),
    )
