"""Finished runs replayed in Meshcat, and the standalone ``replay.html``.

- :func:`RecordReplay` plays a :class:`~ptsf_drake.baxter.simulation.SimulationLog`
  into a Meshcat recording (optionally also live, paced at real time);
- :func:`RecordComparison` plays several runs *side by side*, in one scene and
  one recording (one time slider): one arm per run, ``spacing_m`` apart along
  y, each with its own copy of the obstacles, tool paths, h bars and a sign
  with its label;
- :func:`write_replay` and :func:`write_comparison_replay` save them as one
  standalone HTML file (``Meshcat.StaticHtml()``: no server, no Python needed
  to view it).

The arm is Baxter's unless ``add_robot`` adds another robot (the Panda of a
guard's tick log, ``tools/guard_replay``); a run is a study's ``SimulationLog``
or a :class:`ReplayLog`, whose scene is a list of obstacles instead of a
scenario.

Paths: a single run is drawn as in a live diagram (the arm under
``/drake/visualizer``, the scene under ``/ptsf``); run i of a comparison under
``/drake/visualizer/run<i>`` and ``/ptsf/run<i>``, both nodes offset by
``(0, i * spacing_m, 0)``.
"""

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder

from ptsf_drake.baxter.meshcat_scene import (
    FRAMES_PER_SECOND,
    SCENE_PREFIX,
    MakeLocalMeshcat,
    StudyScene,
    _default_camera,
    _sign_text,
    frame_activity,
    set_default_view,
)
from ptsf_drake.baxter.model import AddBaxterPlantSceneGraph
from ptsf_drake.errors import ConfigurationError

COMPARISON_SPACING_M = 1.2
"""Default distance between the arms of a side-by-side comparison, along y."""
ARM_PREFIX = "visualizer"
"""The ``MeshcatVisualizer`` prefix of a replayed arm (``/drake/visualizer``)."""


@dataclass
class ReplayLog:
    """A run to replay that is no study's ``SimulationLog``: one row per tick
    of any robot, among ``obstacles`` (a guard's tick log, say:
    ``tools/guard_replay``)."""

    t: np.ndarray
    """(K,) tick times (s), increasing, from 0."""
    q: np.ndarray
    """(K, n) the robot's positions."""
    h: np.ndarray
    """(K, m) the barriers' h; column i is ``barrier_names[i]``'s."""
    active: np.ndarray
    """(K, m) booleans: is the row binding (its obstacle drawn active)?"""
    barrier_names: list[str]
    """Labels ``<obstacle>@<point>`` (:func:`shape_of_barrier`)."""
    obstacles: list
    """What to draw (``scenario.Obstacle`` s, e.g. ``config_obstacles``)."""
    camera: tuple
    """``(target, eye)`` of the default view."""
    label: str = ""
    """The sign above the scene ("" for none)."""
    p_tool: np.ndarray | None = None
    """(K, 3) a point of the robot drawn with its path, or None."""
    p_tool_desired: np.ndarray | None = None
    """(K, 3) its desired path (drawn green), or None."""
    scenario: None = None
    """None: a ``SimulationLog``'s scenario is what this log replaces."""


def _AddBaxter(builder: DiagramBuilder):
    plant, scene_graph = AddBaxterPlantSceneGraph(builder, 0.0)
    plant.Finalize()
    return plant, scene_graph


def _camera(log) -> tuple[np.ndarray, np.ndarray]:
    """(target, eye) of a run's default view."""
    if log.scenario is not None:
        return _default_camera(log.scenario)
    return tuple(np.asarray(x, dtype=float) for x in log.camera)


def _label(log) -> str:
    return _sign_text(log.scenario) if log.scenario is not None else log.label


def _tick_at(log, t: float) -> int:
    """The run's tick shown at recording time ``t``: the nearest one (a
    study's ticks are every ``control_period_s``)."""
    last = log.t.size - 1
    if log.scenario is not None:
        return int(min(round(t / log.scenario.control_period_s), last))
    k = int(np.searchsorted(log.t, t))
    if k > last:
        return last
    if k > 0 and t - log.t[k - 1] <= log.t[k] - t:
        return k - 1
    return k


class _ReplayRecorder:
    """Plays finished runs at once, one arm each, into one Meshcat recording.

    ``add_robot(builder)`` adds the arm and returns its finalized plant and
    its SceneGraph (default: Baxter's, ``AddBaxterPlantSceneGraph``).
    """

    def __init__(
        self,
        meshcat: Meshcat,
        *,
        num_arms: int,
        side_by_side: bool,
        frames_per_second: float,
        live: bool,
        add_robot: Callable | None = None,
    ):
        self.meshcat = meshcat
        self.fps = float(frames_per_second)
        builder = DiagramBuilder()
        self.plant, scene_graph = (add_robot or _AddBaxter)(builder)
        self.side_by_side = side_by_side
        self.prefixes = (
            [f"{ARM_PREFIX}/run{i}" for i in range(num_arms)]
            if side_by_side
            else [ARM_PREFIX]
        )
        self.visualizers = [
            MeshcatVisualizer.AddToBuilder(
                builder,
                scene_graph,
                meshcat,
                MeshcatVisualizerParams(publish_period=1.0 / self.fps, prefix=prefix),
            )
            for prefix in self.prefixes
        ]
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyMutableContextFromRoot(self.context)
        self.visualizer_contexts = [
            v.GetMyContextFromRoot(self.context) for v in self.visualizers
        ]
        meshcat.Delete(SCENE_PREFIX)
        meshcat.Delete(f"/drake/{ARM_PREFIX}")
        meshcat.DeleteRecording()
        self.live = live
        meshcat.StartRecording(self.fps, set_visualizations_while_recording=live)

    def Play(
        self,
        logs: Sequence,
        labels: Sequence[str],
        *,
        spacing_m: float,
        realtime_rate: float | None,
    ) -> list[StudyScene]:
        """Draws each run's scene and records every frame of all runs."""
        if len(logs) != len(self.prefixes):
            raise ConfigurationError(
                f"{len(logs)} runs for a recorder of {len(self.prefixes)} arms"
            )
        single = not self.side_by_side
        offsets = [np.array([0.0, i * spacing_m, 0.0]) for i in range(len(logs))]
        if single:
            target, eye = _camera(logs[0])
            set_default_view(self.meshcat, logs[0].scenario, eye=eye, target=target)
            eye = None
        else:  # all the arms, from the front, a little from above
            target = _camera(logs[0])[0] + np.mean(offsets, axis=0)
            span = offsets[-1][1] + 1.2
            eye = target + np.array([0.7 * span, 0.0, 0.25 * span])
            set_default_view(self.meshcat, logs[0].scenario, eye=eye, target=target)
        scenes, per_frame = [], []
        for i, (log, label) in enumerate(zip(logs, labels, strict=True)):
            prefix = SCENE_PREFIX if single else f"{SCENE_PREFIX}/run{i}"
            paths = [p for p in (log.p_tool_desired, log.p_tool) if p is not None]
            scene = StudyScene(
                meshcat=self.meshcat,
                scenario=log.scenario,
                barrier_labels=log.barrier_names,
                footprint=np.vstack(paths) if paths else None,
                prefix=prefix,
                sign_facing=None if eye is None else eye - offsets[i],
                bars_above=not single,
                obstacles=None if log.scenario is not None else log.obstacles,
                camera=None if log.scenario is not None else _camera(log),
            )
            scene.Draw(reference_path=log.p_tool_desired)
            if log.p_tool is not None:
                scene.DrawToolMarker()
            if label:
                scene.DrawLabel(label)
            if log.barrier_names:
                scene.DrawBarrierBars(log.h[0])
            if not single:
                X = RigidTransform(offsets[i])
                self.meshcat.SetTransform(prefix, X)
                self.meshcat.SetTransform(f"/drake/{self.prefixes[i]}", X)
            rows = np.asarray(log.active).reshape(log.t.size, -1)
            shapes = np.array([scene.ShapeActivity(r) for r in rows]).reshape(
                log.t.size, len(scene.shapes)
            )
            per_frame.append(frame_activity(log.t, shapes, self.fps))
            scenes.append(scene)
        num_frames = max(f.shape[0] for f in per_frame)
        wall_start = time.perf_counter()
        for f in range(num_frames):
            t = f / self.fps
            self.context.SetTime(t)
            for i, log in enumerate(logs):
                if f >= per_frame[i].shape[0]:
                    continue  # this run has ended: the recording holds its end
                k = _tick_at(log, t)
                self.plant.SetPositions(self.plant_context, log.q[k])
                self.visualizers[i].ForcedPublish(self.visualizer_contexts[i])
                scenes[i].SetActivity(per_frame[i][f], t)
                if log.p_tool is not None:
                    scenes[i].SetToolMarker(log.p_tool[k], t)
                scenes[i].SetMovingSpheres(log.t[k], t)
                if log.barrier_names:
                    scenes[i].SetBarrierLevels(log.h[k], t, per_frame[i][f])
            if realtime_rate is not None:
                delay = t / realtime_rate - (time.perf_counter() - wall_start)
                if delay > 0:
                    time.sleep(delay)
        for scene, log in zip(scenes, logs, strict=True):
            if log.p_tool is not None:
                scene.SetActualPath(log.t, log.p_tool, recording=True)
        return scenes

    def Publish(self) -> None:
        self.meshcat.StopRecording()
        animation = self.meshcat.get_mutable_recording()
        animation.set_autoplay(True)
        animation.set_clamp_when_finished(True)
        self.meshcat.PublishRecording()


def _check_rate(realtime_rate):
    if realtime_rate is not None and not (
        math.isfinite(realtime_rate) and realtime_rate > 0
    ):
        raise ConfigurationError(f"realtime_rate={realtime_rate!r} must be > 0")


def RecordReplay(
    log,
    meshcat: Meshcat,
    *,
    realtime_rate: float | None = None,
    frames_per_second: float = FRAMES_PER_SECOND,
    label: str | None = None,
    add_robot: Callable | None = None,
) -> StudyScene:
    """Plays a finished run into ``meshcat``'s recording and publishes it.

    Args:
        log: a ``SimulationLog`` of the study (Baxter's arm) or a
            :class:`ReplayLog`.
        meshcat: where to draw; its previous recording is replaced.
        realtime_rate: if given, each frame is also shown live, paced at this
            rate (1.0: real time); otherwise the frames are only recorded.
        frames_per_second: the recording's frame rate.
        label: the sign above the scene (default: the method and its gain,
            ``scenario.method_label`` with the gain, or ``ReplayLog.label``;
            "" for none).
        add_robot: ``add_robot(builder) -> (plant, scene_graph)`` adds the
            arm, its plant finalized (default: Baxter's).

    Returns:
        the scene drawn.
    """
    _check_rate(realtime_rate)
    recorder = _ReplayRecorder(
        meshcat,
        num_arms=1,
        side_by_side=False,
        frames_per_second=frames_per_second,
        live=realtime_rate is not None,
        add_robot=add_robot,
    )
    (scene,) = recorder.Play(
        [log],
        [_label(log) if label is None else label],
        spacing_m=0.0,
        realtime_rate=realtime_rate,
    )
    recorder.Publish()
    return scene


def RecordComparison(
    logs: Mapping[str, object],
    meshcat: Meshcat,
    *,
    realtime_rate: float | None = None,
    spacing_m: float = COMPARISON_SPACING_M,
    frames_per_second: float = FRAMES_PER_SECOND,
    add_robot: Callable | None = None,
) -> list[StudyScene]:
    """Plays several runs side by side, at once, each under a sign with its name.

    Args:
        logs: ``{label: SimulationLog}``, left to right as seen from the
            default camera (e.g. ``{"PTSf": ..., "ESf (rho = 4)": ...}``).
        meshcat: where to draw; its previous recording is replaced.
        realtime_rate: as in :func:`RecordReplay`.
        spacing_m: distance between neighbouring arms, along y (> 0).
        frames_per_second: the recording's frame rate.
        add_robot: as in :func:`RecordReplay`.

    Returns:
        the scenes, in order; run i is drawn under ``/ptsf/run<i>`` and its arm
        under ``/drake/visualizer/run<i>``, both offset by ``i * spacing_m``
        along y. A run shorter than the others holds its last pose.
    """
    _check_rate(realtime_rate)
    if not logs:
        raise ConfigurationError("logs is empty; give at least one run")
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise ConfigurationError(f"spacing_m={spacing_m!r} must be finite and > 0")
    recorder = _ReplayRecorder(
        meshcat,
        num_arms=len(logs),
        side_by_side=True,
        frames_per_second=frames_per_second,
        live=realtime_rate is not None,
        add_robot=add_robot,
    )
    scenes = recorder.Play(
        list(logs.values()),
        list(logs),
        spacing_m=spacing_m,
        realtime_rate=realtime_rate,
    )
    recorder.Publish()
    return scenes


def write_replay(
    log, path: str | Path, *, meshcat: Meshcat | None = None, **kwargs
) -> Path:
    """Writes ``replay.html``: the run's recording as one standalone file.

    Args:
        log: a ``SimulationLog`` of the study or a :class:`ReplayLog`.
        path: the file to write.
        meshcat: record into this one (default: a private, local Meshcat).
        kwargs: :func:`RecordReplay`'s (``add_robot``, ``frames_per_second``,
            ``label``).
    """
    if meshcat is None:
        meshcat = MakeLocalMeshcat()
    RecordReplay(log, meshcat, **kwargs)
    path = Path(path)
    path.write_text(meshcat.StaticHtml(), encoding="utf-8")
    return path


def write_comparison_replay(
    logs: Mapping[str, object],
    path: str | Path,
    *,
    meshcat: Meshcat | None = None,
    spacing_m: float = COMPARISON_SPACING_M,
) -> Path:
    """Writes one standalone HTML replaying ``{label: log}`` side by side
    (:func:`RecordComparison`)."""
    if meshcat is None:
        meshcat = MakeLocalMeshcat()
    RecordComparison(logs, meshcat, spacing_m=spacing_m)
    path = Path(path)
    path.write_text(meshcat.StaticHtml(), encoding="utf-8")
    return path
