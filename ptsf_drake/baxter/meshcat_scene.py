"""The study's scene in Meshcat: the arm, the obstacles, the tool paths, the filter.

The scene, under ``/ptsf`` (the arm itself is the ``MeshcatVisualizer``'s, under
``/drake/visualizer``):

- every obstacle of the scenario (``scenario.OBSTACLE_KINDS``: spheres, boxes,
  capsules, cylinders) as its Drake shape, translucent blue while its barriers
  are inactive and translucent orange while the filter's QP row of one of
  them is binding;
- every moving sphere (``Scenario.moving_spheres``) as a ball that follows
  its path (:meth:`StudyScene.SetMovingSpheres`), coloured like the others;
- every plane obstacle (a ``HalfSpace``, which Meshcat cannot draw) as a table
  top, a thin box whose top face is the plane, wood-coloured, orange while its
  barrier is binding;
- the reference tool path (green) and the actual one (magenta, drawn in pieces
  that appear as the replay reaches them), and a small cyan ball on the tool
  point; paths are lines plus dense point clouds, since WebGL lines are one
  pixel wide;
- a sign naming the method (``PTSf (c = 1.2)``, ``scenario.method_label``),
  a box with a text texture, and left of it one bar per obstacle showing
  h / h(0) of its barrier (the smallest over its rows), green, orange while
  a row binds;

Meshcat's animations hold transforms and properties only, never new objects,
so the activity is shown by toggling the ``visible`` property of two copies of
each obstacle (an idle and an active one), and a bar's length is its node's
``scale``; the recording then carries both.

In a diagram, :func:`AddStudyVisualization` adds a ``MeshcatVisualizer`` and a
:class:`FilterActivityVisualizer` that colours the obstacles and sets the bars
live (and into the recording, when recording). Replays of finished runs are in
:mod:`~ptsf_drake.baxter.replay`, the live and interactive runs in
:mod:`~ptsf_drake.baxter.live` and :mod:`~ptsf_drake.baxter.interactive`.
"""

import itertools
import logging
import math
import tempfile
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    Box,
    HalfSpace,
    Meshcat,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.perception import PointCloud
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem

from ptsf_drake.baxter.model import (
    TOOL_FRAME,
    baxter_plant,
)
from ptsf_drake.baxter.scenario import (
    Scenario,
    method_label,
    moving_sphere_names,
    moving_sphere_path,
    scenario_obstacles,
)
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.robot_terms import ControlPoint, RobotTerms

SCENE_PREFIX = "/ptsf"
FRAMES_PER_SECOND = 64.0
"""Frame rate of the recordings (Drake's default: a 1/64 s publish period)."""

OBSTACLE_IDLE_RGBA = Rgba(0.25, 0.45, 0.95, 0.35)
OBSTACLE_ACTIVE_RGBA = Rgba(1.0, 0.6, 0.0, 0.6)
TABLE_IDLE_RGBA = Rgba(0.62, 0.45, 0.28, 1.0)
TABLE_ACTIVE_RGBA = Rgba(1.0, 0.6, 0.0, 1.0)
REFERENCE_PATH_RGBA = Rgba(0.1, 0.7, 0.2, 1.0)
ACTUAL_PATH_RGBA = Rgba(0.8, 0.0, 0.8, 1.0)
TOOL_MARKER_RGBA = Rgba(0.0, 0.9, 0.9, 1.0)

TABLE_THICKNESS_M = 0.02
TABLE_MARGIN_M = 0.15
"""How far the table top extends beyond the tool paths' footprint."""
TOOL_MARKER_RADIUS_M = 0.012
PATH_PIECE_S = 0.05
"""Duration covered by each piece of the actual tool path in a replay."""
PATH_DOT_M = 0.004
"""Size of the dots the tool paths are drawn with."""
PATH_DOT_SPACING_M = 0.001
LABEL_WIDTH_M = 0.6
"""Width of the sign above the scene (its height is a quarter of it)."""
LABEL_HEIGHT_ABOVE_M = 0.62
"""Height of the sign's centre above the camera's target."""
BAR_LENGTH_M = 0.36
"""Length of an h bar at h = h(0)."""
BAR_HEIGHT_M = 0.035
BAR_SPACING_M = 0.055
"""Vertical distance between the h bars' rows (left of the sign)."""
BAR_IDLE_RGBA = Rgba(0.15, 0.6, 0.25, 1.0)
BAR_ACTIVE_RGBA = Rgba(1.0, 0.55, 0.0, 1.0)
BAR_TRACK_RGBA = Rgba(0.6, 0.6, 0.6, 1.0)
BAR_MIN_SCALE = 1e-3
"""A bar is never scaled to exactly 0 (three.js cannot invert that)."""


def _densify(points: np.ndarray, spacing_m: float = PATH_DOT_SPACING_M) -> np.ndarray:
    """The polyline through ``points`` (N x 3) resampled every ``spacing_m``."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    if len(points) < 2:
        return points
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= spacing_m:
        return points
    keep = np.concatenate([[True], seg > 0])
    samples = np.linspace(0.0, s[-1], math.ceil(s[-1] / spacing_m) + 1)
    return np.stack(
        [np.interp(samples, s[keep], points[keep, i]) for i in range(3)], axis=1
    )


def _label_image(text: str):
    """White sign, black bold text, 4:1 (the sign's aspect)."""
    from matplotlib import font_manager
    from PIL import Image, ImageDraw, ImageFont

    image = Image.new("RGB", (1024, 256), "white")
    draw = ImageDraw.Draw(image)
    # The DejaVu Sans that matplotlib ships: the same sign on every machine.
    bold = font_manager.FontProperties(family="DejaVu Sans", weight="bold")
    font = ImageFont.truetype(font_manager.findfont(bold), 110)
    size = 110
    while draw.textlength(text, font=font) > 980 and size > 30:
        size -= 10
        font = font.font_variant(size=size)
    draw.text((512, 128), text, fill="black", font=font, anchor="mm")
    return image


def _sign_text(scenario: Scenario) -> str:
    """The method and its gain: ``PTSf (c = 1.2)``, ``ESf (rho = 4)``, ..."""
    return method_label(scenario.filter, rho=scenario.rho, c=scenario.c)


def _point_cloud(points: np.ndarray) -> PointCloud:
    dense = _densify(points)
    cloud = PointCloud(len(dense))
    cloud.mutable_xyzs()[:] = dense.T
    return cloud


def shape_of_barrier(label: str) -> str:
    """The obstacle of a barrier label: ``sphere0@right_tool#1`` -> ``sphere0``."""
    return label.split("@", 1)[0]


def table_pose(normal, offset_m: float, footprint: np.ndarray):
    """Pose and size of a table top whose top face is the plane ``n . p = d``.

    Args:
        normal: the plane's normal (need not be unit length; ``n`` is it
            normalized, as in ``PlaneBarrier``).
        offset_m: d, the plane's distance from the origin along ``n``.
        footprint: points (N x 3) the table must extend under, projected onto
            the plane; the table covers their extent plus ``TABLE_MARGIN_M``.

    Returns:
        (X_WT, size): the pose of the box's centre, with its z axis along the
        normal, and the box's size (x, y, z) in metres.
    """
    n = np.asarray(normal, dtype=float)
    norm = np.linalg.norm(n)
    if not norm > 0:
        raise ConfigurationError(f"normal={list(normal)!r} must be non-zero")
    n = n / norm
    d = float(offset_m)
    R_WT = RotationMatrix.MakeFromOneVector(n, 2)
    pts = np.atleast_2d(np.asarray(footprint, dtype=float))
    local = pts @ R_WT.matrix()  # coordinates in the table's frame
    lo = local[:, :2].min(axis=0) - TABLE_MARGIN_M
    hi = local[:, :2].max(axis=0) + TABLE_MARGIN_M
    centre_local = np.array([*(0.5 * (lo + hi)), d - 0.5 * TABLE_THICKNESS_M])
    size = np.array([*(hi - lo), TABLE_THICKNESS_M])
    return RigidTransform(R_WT, R_WT.matrix() @ centre_local), size


def reference_tool_path(scenario: Scenario, num_points: int = 241) -> np.ndarray:
    """The tool point along the scenario's reference, (num_points x 3), metres."""
    reference = ParabolicReference(
        q_start=scenario.q_start,
        q_apex=scenario.q_apex,
        q_goal=scenario.q_goal,
        duration_s=scenario.duration_s,
    )
    terms = RobotTerms(baxter_plant(), [ControlPoint(frame=TOOL_FRAME)])
    n = terms.nv
    times = np.linspace(0.0, scenario.duration_s, num_points)
    return np.array(
        [
            terms.Update(reference.Evaluate(t)[0], np.zeros(n), dynamics=False)
            .points[0]
            .p
            for t in times
        ]
    )


def frame_activity(
    t: np.ndarray, active: np.ndarray, frames_per_second: float = FRAMES_PER_SECOND
) -> np.ndarray:
    """Per recording frame: was each column of ``active`` true during that frame?

    Frame f shows the interval ``((f - 1) / fps, f / fps]`` (frame 0 shows t = 0,
    the last frame also the ticks after it), so an activation shorter than a
    frame still shows for one frame.

    Args:
        t: tick times (K,), increasing, starting at 0.
        active: (K, m) booleans.

    Returns:
        (F, m) booleans, F = floor(t[-1] * fps) + 1.
    """
    t = np.asarray(t, dtype=float)
    active = np.asarray(active, dtype=bool).reshape(t.size, -1)
    num_frames = math.floor(t[-1] * frames_per_second + 1e-9) + 1
    # Frame of each tick: the first frame whose time is >= t_k (the last
    # frame for the ticks after it, when t[-1] is not on a frame).
    frame_of_tick = np.minimum(
        np.ceil(t * frames_per_second - 1e-9).astype(int), num_frames - 1
    )
    out = np.zeros((num_frames, active.shape[1]), dtype=bool)
    for j in range(active.shape[1]):
        np.logical_or.at(out[:, j], frame_of_tick[active[:, j]], True)
    return out


class StudyScene:
    """The obstacles, tool paths and activity colours of one run on a Meshcat.

    Args:
        meshcat: where to draw.
        scenario: the run (its obstacles are drawn); None: a scene of
            ``obstacles`` only (no moving spheres, no reference tool path).
        barrier_labels: the filter's barrier labels, in diagnostics order
            (``SafetyFilter.barriers[i].label`` or ``SimulationLog.barrier_names``);
            each maps to the obstacle it guards with :func:`shape_of_barrier`.
        footprint: points the table must extend under (default: the reference
            tool path; without a scenario, the origin).
        prefix: the Meshcat path of the scene.
        sign_facing: the point, in the scene's frame, the sign and the h bars
            turn to (default: the default camera's eye).
        bars_above: draw the h bars above the sign (default: left of it).
        obstacles: the obstacles to draw (``scenario.Obstacle`` s, e.g.
            :func:`~ptsf_drake.baxter.scenario.config_obstacles`; default: the
            scenario's).
        camera: ``(target, eye)`` of the default view, which the sign faces
            (default: the scenario's, :func:`set_default_view`).
    """

    def __init__(
        self,
        *,
        meshcat: Meshcat,
        scenario: Scenario | None,
        barrier_labels: Sequence[str],
        footprint: np.ndarray | None = None,
        prefix: str = SCENE_PREFIX,
        sign_facing=None,
        bars_above: bool = False,
        obstacles: Sequence | None = None,
        camera: tuple | None = None,
    ):
        if scenario is None and (obstacles is None or camera is None):
            raise ConfigurationError(
                "a StudyScene without a scenario needs its obstacles and camera"
            )
        self.meshcat = meshcat
        self._sign_facing = sign_facing
        self._bars_above = bars_above
        self.scenario = scenario
        self.camera = tuple(
            np.asarray(x, dtype=float)
            for x in (camera if camera is not None else _default_camera(scenario))
        )
        self.prefix = prefix.rstrip("/")
        self.obstacles = list(
            scenario_obstacles(scenario) if obstacles is None else obstacles
        )
        self.moving_paths = {}
        if scenario is not None:
            self.moving_paths = {
                name: (moving_sphere_path(spec, scenario.sim_duration_s), spec.radius_m)
                for spec, name in zip(
                    scenario.moving_spheres, moving_sphere_names(scenario), strict=True
                )
            }
        self.shapes = [obstacle.name for obstacle in self.obstacles]
        self.shapes += list(self.moving_paths)  # after the static ones
        self.barrier_labels = list(barrier_labels)
        self._shape_of_row = []
        for label in self.barrier_labels:
            shape = shape_of_barrier(label)
            if shape not in self.shapes:
                raise ConfigurationError(
                    f"barrier label {label!r} names no obstacle of the scene; "
                    f"obstacles: {', '.join(self.shapes) or 'none'}"
                )
            self._shape_of_row.append(self.shapes.index(shape))
        self._footprint = footprint
        self._h_ref = np.ones(len(self.shapes))
        self._bar_shapes: list[int] = []

    def path(self, *parts: str) -> str:
        return "/".join([self.prefix, *parts])

    # ---- static objects ---------------------------------------------------

    def Draw(self, reference_path: np.ndarray | None = None) -> None:
        """Draws the obstacles (idle colour) and the reference tool path
        (default: the scenario's; none without a scenario)."""
        mc = self.meshcat
        if reference_path is None and self.scenario is not None:
            reference_path = reference_tool_path(self.scenario)
        if self._footprint is None:
            self._footprint = self._DefaultFootprint(reference_path)
        for obstacle in self.obstacles:
            shape, X_WG = obstacle.geometry()
            idle, active = OBSTACLE_IDLE_RGBA, OBSTACLE_ACTIVE_RGBA
            if isinstance(shape, HalfSpace):  # Meshcat draws none: a table top
                n = X_WG.rotation().col(2)
                X_WG, size = table_pose(n, n @ X_WG.translation(), self._footprint)
                shape, idle, active = Box(*size), TABLE_IDLE_RGBA, TABLE_ACTIVE_RGBA
            for state, rgba in (("idle", idle), ("active", active)):
                mc.SetObject(self.path(obstacle.name, state), shape, rgba)
            mc.SetTransform(self.path(obstacle.name), X_WG)
        for name, (_, radius_m) in self.moving_paths.items():
            for state, rgba in (
                ("idle", OBSTACLE_IDLE_RGBA),
                ("active", OBSTACLE_ACTIVE_RGBA),
            ):
                mc.SetObject(self.path(name, state), Sphere(radius_m), rgba)
        self.SetMovingSpheres(0.0)
        self.SetActivity(np.zeros(len(self.shapes), dtype=bool))
        if reference_path is not None:
            self.SetPath(
                "reference_path", reference_path, REFERENCE_PATH_RGBA, PATH_DOT_M
            )

    def _DefaultFootprint(self, reference_path=None) -> np.ndarray:
        if reference_path is not None:
            return reference_path
        if self.scenario is not None:
            return reference_tool_path(self.scenario)
        return np.zeros((1, 3))

    def SetPath(self, name: str, points: np.ndarray, rgba: Rgba, size_m: float):
        """A path through ``points`` (N x 3) at ``/ptsf/<name>``.

        Drawn as a line and as a dense point cloud of ``size_m`` dots, since
        WebGL draws lines one pixel wide whatever their width.
        """
        self.meshcat.SetLine(self.path(name, "line"), _densify(points).T, 2.0, rgba)
        self.meshcat.SetObject(
            self.path(name, "dots"), _point_cloud(points), size_m, rgba
        )

    # ---- moving the obstacles as drawn ---------------------------------------

    def _obstacle(self, name: str):
        if name in self.moving_paths:
            raise ConfigurationError(
                f"obstacle {name!r} is a moving sphere: it follows its path "
                "(SetMovingSpheres)"
            )
        if name not in self.shapes:
            raise ConfigurationError(
                f"obstacle {name!r} is not in the scene; obstacles: "
                f"{', '.join(self.shapes) or 'none'}"
            )
        return self.obstacles[self.shapes.index(name)]

    def MoveSphere(
        self, name: str, center_m, radius_m: float, time_in_recording=None
    ) -> None:
        """Draws sphere ``name`` at ``center_m`` with ``radius_m`` (the drawing
        only: the filter's barrier is not changed here)."""
        obstacle = self._obstacle(name)
        if obstacle.kind.key != "spheres":
            raise ConfigurationError(f"obstacle {name!r} is a {obstacle.kind.key}")
        if not (math.isfinite(radius_m) and radius_m > 0):
            raise ConfigurationError(f"radius_m={radius_m!r} must be finite and > 0")
        mc = self.meshcat
        mc.SetTransform(
            self.path(name), RigidTransform(np.asarray(center_m)), time_in_recording
        )
        scale = [radius_m / obstacle.spec.radius_m] * 3
        for state in ("idle", "active"):
            mc.SetProperty(self.path(name, state), "scale", scale, time_in_recording)

    def MovePlane(self, name: str, offset_m: float, time_in_recording=None) -> None:
        """Draws plane ``name`` (its table top) at ``n . p = offset_m``."""
        obstacle = self._obstacle(name)
        if obstacle.kind.key != "planes":
            raise ConfigurationError(f"obstacle {name!r} is a {obstacle.kind.key}")
        footprint = (
            self._footprint if self._footprint is not None else self._DefaultFootprint()
        )
        X_WT, _ = table_pose(obstacle.spec.normal, offset_m, footprint)
        self.meshcat.SetTransform(self.path(name), X_WT, time_in_recording)

    def SetMovingSpheres(self, t: float, time_in_recording=None) -> None:
        """Puts each moving sphere where its path is at time ``t`` (and
        records it when recording)."""
        for name, (path, _) in self.moving_paths.items():
            self.meshcat.SetTransform(
                self.path(name), RigidTransform(path.value(t)[:, 0]), time_in_recording
            )

    # ---- activity ---------------------------------------------------------

    def ShapeActivity(self, row_active: np.ndarray) -> np.ndarray:
        """Per obstacle: is any of its barriers' rows active? (rows -> shapes)."""
        row_active = np.asarray(row_active, dtype=bool).reshape(-1)
        if row_active.size != len(self._shape_of_row):
            raise ConfigurationError(
                f"{row_active.size} activity values for "
                f"{len(self._shape_of_row)} barriers"
            )
        out = np.zeros(len(self.shapes), dtype=bool)
        for row, shape in enumerate(self._shape_of_row):
            out[shape] |= row_active[row]
        return out

    def SetActivity(self, shape_active: np.ndarray, time_in_recording=None) -> None:
        """Shows each obstacle idle or active (and records it when recording)."""
        for name, on in zip(self.shapes, shape_active, strict=True):
            on = bool(on)
            self.meshcat.SetProperty(
                self.path(name, "idle"), "visible", not on, time_in_recording
            )
            self.meshcat.SetProperty(
                self.path(name, "active"), "visible", on, time_in_recording
            )

    def ShapeValues(self, h_rows: np.ndarray) -> np.ndarray:
        """Per obstacle: the smallest h of its barriers' rows (inf: none)."""
        h_rows = np.asarray(h_rows, dtype=float).reshape(-1)
        if h_rows.size != len(self._shape_of_row):
            raise ConfigurationError(
                f"{h_rows.size} barrier values for {len(self._shape_of_row)} barriers"
            )
        out = np.full(len(self.shapes), np.inf)
        for row, shape in enumerate(self._shape_of_row):
            out[shape] = min(out[shape], h_rows[row])
        return out

    def DrawBarrierBars(self, h_ref_rows: np.ndarray) -> None:
        """One bar per guarded obstacle under the sign, of length
        ``BAR_LENGTH_M`` at h = h_ref (the rows' h at t = 0, say).

        The bars then follow :meth:`SetBarrierLevels`; obstacles no barrier
        guards get none.
        """
        h_ref = self.ShapeValues(h_ref_rows)
        self._bar_shapes = [j for j in range(len(self.shapes)) if np.isfinite(h_ref[j])]
        self._h_ref = np.where(h_ref > 0, h_ref, 1.0)
        mc = self.meshcat
        mc.Delete(self.path("h_bars"))
        mc.SetTransform(self.path("h_bars"), self._sign_pose())
        # Left of the sign, one row per bar, centred on the sign's height; or
        # above it, centred on it.
        name_width = 0.2
        width = name_width + 0.01 + BAR_LENGTH_M
        rows = len(self._bar_shapes)
        if self._bars_above:
            x0 = -0.5 * width
            z_top = 0.125 * LABEL_WIDTH_M + (rows - 0.3) * BAR_SPACING_M
        else:
            x0 = -0.5 * LABEL_WIDTH_M - 0.05 - width
            z_top = 0.5 * (rows - 1) * BAR_SPACING_M
        for row, j in enumerate(self._bar_shapes):
            name = self.shapes[j]
            z = z_top - row * BAR_SPACING_M
            self._DrawTextBox(
                self.path("h_bars", name, "name"),
                f"h {name}",
                name_width,
                RigidTransform([x0 + 0.5 * name_width, 0.0, z]),
            )
            level = self.path("h_bars", name, "level")
            mc.SetTransform(level, RigidTransform([x0 + name_width + 0.01, 0.0, z]))
            for state, rgba in (("idle", BAR_IDLE_RGBA), ("active", BAR_ACTIVE_RGBA)):
                bar = f"{level}/scaled/{state}"
                mc.SetObject(bar, Box(BAR_LENGTH_M, 0.004, BAR_HEIGHT_M), rgba)
                mc.SetTransform(bar, RigidTransform([0.5 * BAR_LENGTH_M, 0.0, 0.0]))
            mc.SetObject(
                f"{level}/track", Box(BAR_LENGTH_M, 0.004, 0.004), BAR_TRACK_RGBA
            )
            mc.SetTransform(
                f"{level}/track",
                RigidTransform([0.5 * BAR_LENGTH_M, 0.0, -0.5 * BAR_HEIGHT_M - 0.006]),
            )
        self.SetBarrierLevels(h_ref_rows, None, np.zeros(len(self.shapes), bool))

    def BarScales(self, h_rows: np.ndarray) -> np.ndarray:
        """Per obstacle with a bar: its length as a fraction of ``BAR_LENGTH_M``,
        h / h_ref clipped to [BAR_MIN_SCALE, 1]."""
        h = self.ShapeValues(h_rows)[self._bar_shapes]
        return np.clip(h / self._h_ref[self._bar_shapes], BAR_MIN_SCALE, 1.0)

    def SetBarrierLevels(
        self,
        h_rows: np.ndarray,
        time_in_recording=None,
        shape_active: np.ndarray | None = None,
    ) -> None:
        """Sets each bar's length from the rows' h (and, with ``shape_active``,
        per obstacle as :meth:`ShapeActivity` gives it, its colour); records
        it when recording."""
        if not self._bar_shapes:
            return
        mc = self.meshcat
        scales = self.BarScales(h_rows)
        for i, j in enumerate(self._bar_shapes):
            level = self.path("h_bars", self.shapes[j], "level")
            scale = [float(scales[i]), 1.0, 1.0]
            mc.SetProperty(f"{level}/scaled", "scale", scale, time_in_recording)
            if shape_active is not None:
                on = bool(shape_active[j])
                for state, visible in (("idle", not on), ("active", on)):
                    mc.SetProperty(
                        f"{level}/scaled/{state}", "visible", visible, time_in_recording
                    )

    # ---- a finished run -----------------------------------------------------

    def SetActualPath(
        self,
        t: np.ndarray,
        points: np.ndarray,
        *,
        recording: bool,
        time_offset_s: float = 0.0,
    ) -> None:
        """Draws the actual tool path in pieces of ``PATH_PIECE_S`` seconds.

        With ``recording``, each piece is hidden in the recording until the
        replay reaches the end of the piece (at ``time_offset_s + t``), so the
        path grows with the arm.
        """
        t = np.asarray(t, dtype=float)
        points = np.asarray(points, dtype=float)
        mc = self.meshcat
        mc.Delete(self.path("actual_path"))
        edges = np.arange(0.0, t[-1] + PATH_PIECE_S, PATH_PIECE_S)
        anim = mc.get_mutable_recording() if recording else None
        k = 0
        for start, stop in itertools.pairwise(edges):
            idx = np.flatnonzero((t >= start - 1e-9) & (t <= stop + 1e-9))
            if idx.size < 2:
                continue
            piece = self.path("actual_path", f"{k:04d}")
            mc.SetObject(
                piece, _point_cloud(points[idx]), 1.5 * PATH_DOT_M, ACTUAL_PATH_RGBA
            )
            if anim is not None:
                shown = anim.frame(time_offset_s + float(t[idx[-1]]))
                if shown > 0:
                    anim.SetProperty(0, piece, "visible", False)
                anim.SetProperty(shown, piece, "visible", True)
            k += 1

    def SetToolMarker(self, p_W: np.ndarray, time_in_recording=None) -> None:
        """Moves the tool-point marker to ``p_W``."""
        self.meshcat.SetTransform(
            self.path("tool_point"), RigidTransform(np.asarray(p_W)), time_in_recording
        )

    def _sign_pose(self) -> RigidTransform:
        """The sign's pose: above the camera's target, facing the default camera."""
        target, eye = self.camera
        if self._sign_facing is not None:
            eye = np.asarray(self._sign_facing, dtype=float)
        yaw = math.atan2(eye[1] - target[1], eye[0] - target[0]) + math.pi / 2
        return RigidTransform(
            RotationMatrix.MakeZRotation(yaw),
            target + np.array([0, 0, LABEL_HEIGHT_ABOVE_M]),
        )

    def _DrawTextBox(self, path: str, text: str, width_m: float, X) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            png = Path(tmp) / "label.png"
            _label_image(text).save(png)
            # Meshcat embeds the texture in the scene (and in StaticHtml).
            self.meshcat.SetObject(
                path,
                Box(width_m, 0.002, width_m / 4),
                Rgba(1.0, 1.0, 1.0, 1.0),
                diffuse_map=str(png),
            )
        self.meshcat.SetTransform(path, X)

    def DrawLabel(self, text: str) -> None:
        """A sign reading ``text`` above the scene, facing the default camera."""
        self._DrawTextBox(self.path("label"), text, LABEL_WIDTH_M, self._sign_pose())

    def DrawToolMarker(self) -> None:
        self.meshcat.SetObject(
            self.path("tool_point"), Sphere(TOOL_MARKER_RADIUS_M), TOOL_MARKER_RGBA
        )


class FilterActivityVisualizer(LeafSystem):
    """Shows, live in Meshcat, which obstacles the safety filter is guarding.

    .. pydrake_system::

        name: FilterActivityVisualizer
        input_ports:
        - diagnostics

    Each publish reads the ``active`` entries of the ``SafetyFilter``'s
    diagnostics and shows each obstacle in its active colour while any of its
    barriers' QP rows is binding; with ``h_slice``, it also sets the scene's h
    bars (:meth:`StudyScene.SetBarrierLevels`) from the ``h`` entries. While
    the Meshcat is recording (for example after
    ``MeshcatVisualizer.StartRecording()``), both are recorded at the context
    time.

    Args:
        scene: the :class:`StudyScene` to colour.
        active_slice: where ``active`` sits in the diagnostics vector
            (``SafetyFilter.diagnostics_slices()["active"]``).
        diagnostics_size: the size of the diagnostics vector.
        publish_period_s: how often to publish (default: one recording frame).
        h_slice: where ``h`` sits (``diagnostics_slices()["h"]``); None: no bars.
    """

    def __init__(
        self,
        *,
        scene: StudyScene,
        active_slice: slice,
        diagnostics_size: int,
        publish_period_s: float = 1.0 / FRAMES_PER_SECOND,
        h_slice: slice | None = None,
    ):
        super().__init__()
        if not (math.isfinite(publish_period_s) and publish_period_s > 0):
            raise ConfigurationError(
                f"publish_period_s={publish_period_s!r} must be finite and > 0"
            )
        self._scene = scene
        self._slice = active_slice
        self._h_slice = h_slice
        self._diag_port = self.DeclareVectorInputPort("diagnostics", diagnostics_size)
        self.DeclarePeriodicPublishEvent(publish_period_s, 0.0, self._Publish)
        self.DeclareForcedPublishEvent(self._Publish)

    def get_diagnostics_input_port(self):
        return self._diag_port

    def _Publish(self, context):
        diag = self._diag_port.Eval(context)
        t = context.get_time()
        shapes = self._scene.ShapeActivity(diag[self._slice] > 0.5)
        self._scene.SetActivity(shapes, t)
        self._scene.SetMovingSpheres(t, t)
        if self._h_slice is not None:
            self._scene.SetBarrierLevels(diag[self._h_slice], t, shapes)
        return EventStatus.Succeeded()


@dataclass
class StudyVisualization:
    """What :func:`AddStudyVisualization` added: use it to record and replay."""

    meshcat: Meshcat
    visualizer: MeshcatVisualizer
    scene: StudyScene
    activity: FilterActivityVisualizer | None

    def StartRecording(self) -> None:
        """Records every following publish (arm and activity) into the animation."""
        self.visualizer.StartRecording(set_transforms_while_recording=True)

    def PublishRecording(self, log=None) -> None:
        """Stops recording and publishes the animation (with ``log``: and the
        actual tool path, growing with the replay)."""
        self.visualizer.StopRecording()
        if log is not None:
            self.scene.SetActualPath(log.t, log.p_tool, recording=True)
        self.visualizer.PublishRecording()

    def WriteReplay(self, path: str | Path) -> Path:
        """Saves the scene and the published recording as standalone HTML."""
        path = Path(path)
        path.write_text(self.meshcat.StaticHtml(), encoding="utf-8")
        return path


def AddStudyVisualization(
    builder: DiagramBuilder,
    scene_graph: SceneGraph,
    meshcat: Meshcat,
    scenario: Scenario,
    *,
    safety_filter=None,
    params: MeshcatVisualizerParams | None = None,
    default_view: bool = True,
) -> StudyVisualization:
    """Adds the arm's ``MeshcatVisualizer`` and the study's scene to a diagram.

    Args:
        builder: the diagram being built (holding the plant and ``scene_graph``).
        scene_graph: the plant's SceneGraph.
        meshcat: where to draw.
        scenario: the run; its obstacles and reference path are drawn.
        safety_filter: the ``SafetyFilter`` whose activity colours the
            obstacles (default: the builder's system named ``safety_filter``,
            if any; without one the obstacles stay in their idle colour).
        params: for the ``MeshcatVisualizer`` (default: Drake's, illustration
            geometry published every 1/64 s).
        default_view: set the default camera (False: keep the viewer's).

    The h bars start full at the barriers' h at the scenario's initial state.
    """
    params = params or MeshcatVisualizerParams()
    visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)
    visualizer.set_name("meshcat_visualizer")
    if safety_filter is None and builder.HasSubsystemNamed("safety_filter"):
        safety_filter = builder.GetSubsystemByName("safety_filter")
    labels = [b.label for b in safety_filter.barriers] if safety_filter else []
    scene = StudyScene(meshcat=meshcat, scenario=scenario, barrier_labels=labels)
    scene.Draw()
    scene.DrawLabel(_sign_text(scenario))
    if default_view:
        set_default_view(meshcat, scenario)
    activity = None
    if safety_filter is not None and labels:
        q0 = np.add(scenario.q_start, scenario.initial_offset_rad)
        _, _, h0, _ = safety_filter.CalcRows(
            0.0, q0, np.asarray(scenario.initial_velocity_rad_s, dtype=float)
        )
        scene.DrawBarrierBars(h0)
        diag_port = safety_filter.get_diagnostics_output_port()
        slices = safety_filter.diagnostics_slices()
        activity = builder.AddNamedSystem(
            "filter_activity_visualizer",
            FilterActivityVisualizer(
                scene=scene,
                active_slice=slices["active"],
                diagnostics_size=diag_port.size(),
                publish_period_s=params.publish_period,
                h_slice=slices["h"],
            ),
        )
        builder.Connect(diag_port, activity.get_diagnostics_input_port())
    return StudyVisualization(
        meshcat=meshcat, visualizer=visualizer, scene=scene, activity=activity
    )


# ---- the Meshcat and its camera ---------------------------------------------


@contextmanager
def _quiet_drake_info():
    logger = logging.getLogger("drake")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        logger.setLevel(level)


def MakeLocalMeshcat(*, port: int | None = 0, quiet: bool = True) -> Meshcat:
    """A Meshcat serving on localhost only (port 0: any free port)."""
    params = MeshcatParams(host="localhost", port=port, show_stats_plot=False)
    if not quiet:
        return Meshcat(params)
    with _quiet_drake_info():
        return Meshcat(params)


def _default_camera(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(target, eye): the task seen from the front right, a little from above."""
    centre = (
        np.asarray(scenario.spheres[0].center_m)
        if scenario.spheres
        else np.array([0.6, -0.4, 0.0])
    )
    target = centre + np.array([-0.15, 0.0, 0.0])
    return target, target + np.array([1.7, -0.45, 0.75])


def set_default_view(
    meshcat: Meshcat, scenario: Scenario | None, *, eye=None, target=None
) -> None:
    """The scenario's default camera (or one at ``eye`` looking at ``target``;
    both given, ``scenario`` may be None), a plain white background and no
    axes triad (Meshcat's gradient box shows its edges in software renderers)."""
    meshcat.SetProperty("/Background", "visible", False)
    meshcat.SetProperty("/Axes", "visible", False)
    if eye is None or target is None:
        default_target, default_eye = _default_camera(scenario)
    meshcat.SetCamera(Meshcat.PerspectiveCamera(fov=45.0))
    meshcat.SetCameraPose(
        default_eye if eye is None else np.asarray(eye, dtype=float),
        default_target if target is None else np.asarray(target, dtype=float),
    )
