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

Paths: a single run is drawn as in a live diagram (the arm under
``/drake/visualizer``, the scene under ``/ptsf``); run i of a comparison under
``/drake/visualizer/run<i>`` and ``/ptsf/run<i>``, both nodes offset by
``(0, i * spacing_m, 0)``.
"""

import math
import time
from collections.abc import Mapping, Sequence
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


class _ReplayRecorder:
    """Plays finished runs at once, one arm each, into one Meshcat recording."""

    def __init__(
        self,
        meshcat: Meshcat,
        *,
        num_arms: int,
        side_by_side: bool,
        frames_per_second: float,
        live: bool,
    ):
        self.meshcat = meshcat
        self.fps = float(frames_per_second)
        builder = DiagramBuilder()
        self.plant, scene_graph = AddBaxterPlantSceneGraph(builder, 0.0)
        self.plant.Finalize()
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
            set_default_view(self.meshcat, logs[0].scenario)
            eye = None
        else:  # all the arms, from the front, a little from above
            target = _default_camera(logs[0].scenario)[0] + np.mean(offsets, axis=0)
            span = offsets[-1][1] + 1.2
            eye = target + np.array([0.7 * span, 0.0, 0.25 * span])
            set_default_view(self.meshcat, logs[0].scenario, eye=eye, target=target)
        scenes, per_frame = [], []
        for i, (log, label) in enumerate(zip(logs, labels, strict=True)):
            prefix = SCENE_PREFIX if single else f"{SCENE_PREFIX}/run{i}"
            scene = StudyScene(
                meshcat=self.meshcat,
                scenario=log.scenario,
                barrier_labels=log.barrier_names,
                footprint=np.vstack([log.p_tool_desired, log.p_tool]),
                prefix=prefix,
                sign_facing=None if eye is None else eye - offsets[i],
                bars_above=not single,
            )
            scene.Draw(reference_path=log.p_tool_desired)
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
                period = log.scenario.control_period_s
                k = int(min(round(t / period), log.t.size - 1))
                self.plant.SetPositions(self.plant_context, log.q[k])
                self.visualizers[i].ForcedPublish(self.visualizer_contexts[i])
                scenes[i].SetActivity(per_frame[i][f], t)
                scenes[i].SetToolMarker(log.p_tool[k], t)
                scenes[i].SetMovingSpheres(log.t[k], t)
                if log.barrier_names:
                    scenes[i].SetBarrierLevels(log.h[k], t, per_frame[i][f])
            if realtime_rate is not None:
                delay = t / realtime_rate - (time.perf_counter() - wall_start)
                if delay > 0:
                    time.sleep(delay)
        for scene, log in zip(scenes, logs, strict=True):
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
) -> StudyScene:
    """Plays a finished Baxter run into ``meshcat``'s recording and publishes it.

    Args:
        log: a ``SimulationLog`` of the study (Baxter's arm).
        meshcat: where to draw; its previous recording is replaced.
        realtime_rate: if given, each frame is also shown live, paced at this
            rate (1.0: real time); otherwise the frames are only recorded.
        frames_per_second: the recording's frame rate.
        label: the sign above the scene (default: the method and its gain,
            ``scenario.method_label`` with the gain; "" for none).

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
    )
    (scene,) = recorder.Play(
        [log],
        [_sign_text(log.scenario) if label is None else label],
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
) -> list[StudyScene]:
    """Plays several runs side by side, at once, each under a sign with its name.

    Args:
        logs: ``{label: SimulationLog}``, left to right as seen from the
            default camera (e.g. ``{"PTSf": ..., "ESf (rho = 4)": ...}``).
        meshcat: where to draw; its previous recording is replaced.
        realtime_rate: as in :func:`RecordReplay`.
        spacing_m: distance between neighbouring arms, along y (> 0).
        frames_per_second: the recording's frame rate.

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
    )
    scenes = recorder.Play(
        list(logs.values()),
        list(logs),
        spacing_m=spacing_m,
        realtime_rate=realtime_rate,
    )
    recorder.Publish()
    return scenes


def write_replay(log, path: str | Path, *, meshcat: Meshcat | None = None) -> Path:
    """Writes ``replay.html``: the run's recording as one standalone file.

    Args:
        log: a ``SimulationLog`` of the study.
        path: the file to write.
        meshcat: record into this one (default: a private, local Meshcat).
    """
    if meshcat is None:
        meshcat = MakeLocalMeshcat()
    RecordReplay(log, meshcat)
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
