"""The Meshcat scene and the replay: what the recording shows is what was simulated.

The replay is decoded from the HTML that ``Meshcat.StaticHtml()`` writes (its
commands are msgpack messages), so these tests read the recorded animation
itself: the arm's link poses, the tool marker and the obstacles' activity
colours at every frame, and compare them with the simulation log.
"""

import base64
import re
import subprocess
import sys

import msgpack
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from ptsf_drake.baxter import replay
from ptsf_drake.baxter.diagram import MakeStudyDiagram
from ptsf_drake.baxter.meshcat_scene import BAR_MIN_SCALE
from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.baxter.scenario import (
    BoxSpec,
    CapsuleSpec,
    CylinderSpec,
    Scenario,
    method_label,
    scenario_obstacles,
)
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.baxter.visualization import (
    FRAMES_PER_SECOND,
    TABLE_MARGIN_M,
    TABLE_THICKNESS_M,
    FilterActivityVisualizer,
    MakeLocalMeshcat,
    RecordComparison,
    StudyScene,
    frame_activity,
    reference_tool_path,
    shape_of_barrier,
    table_pose,
    write_comparison_replay,
    write_replay,
)
from ptsf_drake.errors import ConfigurationError

_BLOB = re.compile(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]+)"')


def decode_commands(html: str) -> list[dict]:
    """The Meshcat commands embedded in a StaticHtml page, in order."""
    return [
        msgpack.unpackb(base64.b64decode(b), raw=False, strict_map_key=False)
        for b in _BLOB.findall(html)
    ]


def animation_tracks(commands) -> dict[tuple[str, str], dict[int, object]]:
    """{(path, track name): {frame: value}} of the page's animation."""
    (anim,) = [c for c in commands if c["type"] == "set_animation"]
    tracks = {}
    for a in anim["animations"]:
        assert a["clip"]["fps"] == FRAMES_PER_SECOND
        for track in a["clip"]["tracks"]:
            tracks[(a["path"], track["name"])] = {
                k["time"]: k["value"] for k in track["keys"]
            }
    return tracks


def value_at(track: dict[int, object], frame: int):
    """A discrete track's value at ``frame`` (the last key at or before it)."""
    keys = [k for k in track if k <= frame]
    return track[max(keys)]


# ---- pure geometry ----------------------------------------------------------


@pytest.mark.parametrize(
    "normal, offset",
    [((0.0, 0.0, 1.0), -0.05), ((0.0, 0.0, 2.0), -0.1), ((0.3, -0.2, 1.0), 0.07)],
)
def test_table_top_face_lies_on_the_plane_and_covers_the_footprint(normal, offset, rng):
    footprint = rng.uniform(-0.5, 0.5, size=(50, 3)) + np.array([0.6, -0.4, 0.0])
    X_WT, size = table_pose(normal, offset, footprint)
    n = np.asarray(normal) / np.linalg.norm(normal)
    d = offset  # as PlaneBarrier: n . p = offset_m with n normalized
    R = X_WT.rotation().matrix()
    np.testing.assert_allclose(R[:, 2], n, atol=1e-12)  # box z along the normal
    assert size[2] == TABLE_THICKNESS_M
    # Every corner of the top face satisfies n . p = d; of the bottom, d - thickness.
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz, level in ((1, d), (-1, d - TABLE_THICKNESS_M)):
                corner = X_WT @ (0.5 * size * np.array([sx, sy, sz]))
                assert n @ corner == pytest.approx(level, abs=1e-12)
    # The footprint projects inside the top face, at least the margin from its edges.
    local = (X_WT.inverse() @ footprint.T).T
    assert np.all(np.abs(local[:, :2]) <= 0.5 * size[:2] - TABLE_MARGIN_M + 1e-12)


def test_table_rejects_a_zero_normal():
    with pytest.raises(ConfigurationError, match="normal"):
        table_pose((0.0, 0.0, 0.0), 0.0, np.zeros((1, 3)))


def test_frame_activity_shows_every_activation_in_the_frame_that_contains_it():
    period, fps = 1e-3, FRAMES_PER_SECOND
    t = np.arange(0, 1001) * period
    active = np.zeros((t.size, 2), dtype=bool)
    active[500, 0] = True  # one tick, shorter than a frame
    active[200:300, 1] = True
    frames = frame_activity(t, active, fps)
    assert frames.shape == (65, 2)
    # Brute force: frame f shows ((f - 1) / fps, f / fps].
    for f in range(frames.shape[0]):
        window = (t > (f - 1) / fps) & (t <= f / fps + 1e-12)
        np.testing.assert_array_equal(frames[f], active[window].any(axis=0))
    assert frames[:, 0].sum() == 1 and frames[32, 0]  # 0.5 s is in (31/64, 32/64]
    # A run that ends between frames: its last ticks show in the last frame.
    last = frame_activity(t[:801], active[:801] | (t[:801, None] > 0.799), fps)
    assert last.shape == (52, 2) and last[-1].all()  # 0.8 s: frames 0..51


def test_barrier_labels_map_to_obstacles():
    assert shape_of_barrier("sphere0") == "sphere0"
    assert shape_of_barrier("plane1@right_tool#2") == "plane1"
    meshcat = MakeLocalMeshcat()
    scene = StudyScene(
        meshcat=meshcat,
        scenario=Scenario(),
        barrier_labels=["sphere0@a#0", "sphere0@b#1", "plane0@a#0", "plane0@b#1"],
    )
    np.testing.assert_array_equal(
        scene.ShapeActivity([False, True, False, False]), [True, False]
    )
    with pytest.raises(ConfigurationError, match="sphere3"):
        StudyScene(meshcat=meshcat, scenario=Scenario(), barrier_labels=["sphere3"])


def _set_transforms(commands) -> dict[str, np.ndarray]:
    return {
        c["path"]: np.reshape(c["matrix"], (4, 4)).T
        for c in commands
        if c["type"] == "set_transform"
    }


def test_every_obstacle_kind_is_drawn_where_its_scenario_puts_it():
    scenario = Scenario(
        boxes=[BoxSpec(rpy_rad=[0.0, 0.2, 0.5])],
        capsules=[CapsuleSpec(start_m=[0.6, -0.5, 0.0], end_m=[0.8, -0.3, 0.3])],
        cylinders=[CylinderSpec()],
    )
    meshcat = MakeLocalMeshcat()
    names = [o.name for o in scenario_obstacles(scenario)]
    scene = StudyScene(meshcat=meshcat, scenario=scenario, barrier_labels=names)
    assert scene.shapes == ["sphere0", "plane0", "box0", "capsule0", "cylinder0"]
    scene.Draw()
    commands = decode_commands(meshcat.StaticHtml())
    objects = {c["path"] for c in commands if c["type"] == "set_object"}
    poses = _set_transforms(commands)
    for obstacle in scenario_obstacles(scenario):
        assert {f"/ptsf/{obstacle.name}/idle", f"/ptsf/{obstacle.name}/active"} <= (
            objects
        )
        if obstacle.kind.key != "planes":  # planes: the table top (tested above)
            _, X_WG = obstacle.geometry()
            np.testing.assert_allclose(
                poses[f"/ptsf/{obstacle.name}"], X_WG.GetAsMatrix4(), atol=1e-12
            )


def test_a_run_with_a_box_replays_with_the_box(tmp_path):
    scenario = Scenario(
        sim_duration_s=0.2,
        boxes=[BoxSpec(center_m=[0.66, -0.48, 0.12], half_extents_m=[0.06] * 3)],
    )
    log = simulate(scenario)
    assert log.barrier_names == ["sphere0", "plane0", "box0"]
    html = write_replay(log, tmp_path / "replay.html").read_text(encoding="utf-8")
    objects = {c["path"] for c in decode_commands(html) if c["type"] == "set_object"}
    assert "/ptsf/box0/idle" in objects


def test_reference_path_runs_from_A_over_B_to_C():
    path = reference_tool_path(Scenario(), num_points=241)
    # The scenario's documented tool points (scenario.py) to 0.1 mm.
    np.testing.assert_allclose(path[0], [0.60, -0.70, 0.00], atol=1e-4)
    np.testing.assert_allclose(path[120], [0.68, -0.43, 0.20], atol=1e-4)
    np.testing.assert_allclose(path[-1], [0.75, -0.15, -0.05], atol=1e-4)


def test_activity_visualizer_shows_the_obstacle_of_each_binding_row():
    meshcat = MakeLocalMeshcat()
    scene = StudyScene(
        meshcat=meshcat, scenario=Scenario(), barrier_labels=["sphere0", "plane0"]
    )
    scene.Draw()
    # diagnostics: h (2), hdot (2), active (2), then anything.
    dut = FilterActivityVisualizer(
        scene=scene, active_slice=slice(4, 6), diagnostics_size=8
    )
    context = dut.CreateDefaultContext()
    for active, expected in (
        ([0, 1], {"sphere0": False, "plane0": True}),
        ([1, 0], {"sphere0": True, "plane0": False}),
    ):
        diag = np.array([0.1, 0.2, 0.0, 0.0, *active, 0.0, 0.0])
        dut.get_diagnostics_input_port().FixValue(context, diag)
        dut.ForcedPublish(context)
        state = {
            c["path"]: c["value"]
            for c in decode_commands(meshcat.StaticHtml())
            if c["type"] == "set_property" and c["property"] == "visible"
        }
        for name, on in expected.items():
            assert state[f"/ptsf/{name}/active"] is on
            assert state[f"/ptsf/{name}/idle"] is (not on)


# ---- the replay of the paper's PTSf run -------------------------------------


@pytest.fixture(scope="module")
def ptsf_replay(tmp_path_factory):
    log = simulate(Scenario())
    path = write_replay(log, tmp_path_factory.mktemp("replay") / "replay.html")
    html = path.read_text(encoding="utf-8")
    return log, html, decode_commands(html)


def _tick(log, frame):
    return int(min(round(frame / FRAMES_PER_SECOND / 1e-3), log.t.size - 1))


def test_replay_is_standalone(ptsf_replay):
    _, html, commands = ptsf_replay
    assert not re.search(r"<script[^>]+src=", html)  # everything inlined
    assert not re.search(r"<link[^>]+href=", html)
    assert not re.search(r"<img[^>]+src=[\"']https?:", html)
    objects = {c["path"] for c in commands if c["type"] == "set_object"}
    assert any(p.startswith("/drake/visualizer/baxter_right_arm/") for p in objects)
    for name in ("sphere0/idle", "sphere0/active", "plane0/idle", "plane0/active"):
        assert f"/ptsf/{name}" in objects
    assert "/ptsf/reference_path/dots" in objects


def test_replay_sphere_has_the_scenario_size_and_place(ptsf_replay):
    log, _, commands = ptsf_replay
    sphere = log.scenario.spheres[0]
    (obj,) = [
        c
        for c in commands
        if c["type"] == "set_object" and c["path"] == "/ptsf/sphere0/idle"
    ]
    assert obj["object"]["geometries"][0]["radius"] == pytest.approx(sphere.radius_m)
    (tf,) = [
        c
        for c in commands
        if c["type"] == "set_transform" and c["path"] == "/ptsf/sphere0"
    ]
    np.testing.assert_allclose(
        np.reshape(tf["matrix"], (4, 4)).T[:3, 3], sphere.center_m
    )


def test_replay_arm_follows_the_simulated_joint_angles(ptsf_replay):
    log, _, commands = ptsf_replay
    tracks = animation_tracks(commands)
    link = "/drake/visualizer/baxter_right_arm/right_tool"
    positions = tracks[(link, ".position")]
    quaternions = tracks[(link, ".quaternion")]
    num_frames = int(log.t[-1] * FRAMES_PER_SECOND) + 1
    assert sorted(positions) == list(range(num_frames))
    plant = MakeBaxterPlant()
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(TOOL_FRAME)
    body = frame.body()
    for f in range(0, num_frames, 7):
        plant.SetPositions(context, log.q[_tick(log, f)])
        X_WB = plant.EvalBodyPoseInWorld(context, body)
        np.testing.assert_allclose(positions[f], X_WB.translation(), atol=1e-9)
        x, y, z, w = quaternions[f]  # three.js order
        q = X_WB.rotation().ToQuaternion().wxyz()
        assert abs(np.dot([w, x, y, z], q)) == pytest.approx(1.0, abs=1e-9)
    # It moves: the tool travels the task's 0.6 m between start and end.
    travel = np.linalg.norm(np.subtract(positions[num_frames - 1], positions[0]))
    assert travel > 0.5


def test_replay_tool_marker_is_on_the_logged_tool_point(ptsf_replay):
    log, _, commands = ptsf_replay
    marker = animation_tracks(commands)[("/ptsf/tool_point", ".position")]
    for f in range(0, len(marker), 5):
        np.testing.assert_allclose(marker[f], log.p_tool[_tick(log, f)], atol=1e-12)


def test_replay_colours_each_obstacle_exactly_while_its_barrier_is_active(
    ptsf_replay,
):
    log, _, commands = ptsf_replay
    tracks = animation_tracks(commands)
    expected = frame_activity(log.t, log.active)
    for j, name in enumerate(("sphere0", "plane0")):
        assert log.barrier_names[j] == name
        active = tracks[(f"/ptsf/{name}/active", ".visible")]
        idle = tracks[(f"/ptsf/{name}/idle", ".visible")]
        shown = np.array([value_at(active, f) for f in range(expected.shape[0])])
        hidden = np.array([value_at(idle, f) for f in range(expected.shape[0])])
        np.testing.assert_array_equal(shown, expected[:, j])
        np.testing.assert_array_equal(hidden, ~expected[:, j])
    # The PTSf guards the sphere on the way up and the table at the end
    # (tests/test_run_cli.py: activation near 1.5 s).
    t_sphere = np.flatnonzero(expected[:, 0]) / FRAMES_PER_SECOND
    t_table = np.flatnonzero(expected[:, 1]) / FRAMES_PER_SECOND
    assert 1.0 < t_sphere.min() < 2.0 and t_sphere.max() < t_table.min()
    assert t_table.max() > 5.0


def test_replay_actual_path_grows_with_the_arm(ptsf_replay):
    log, _, commands = ptsf_replay
    tracks = animation_tracks(commands)
    pieces = sorted({p for (p, name) in tracks if p.startswith("/ptsf/actual_path/")})
    assert len(pieces) >= 100  # 6 s in pieces of 0.05 s
    shown_at = [min(f for f, v in tracks[(p, ".visible")].items() if v) for p in pieces]
    assert shown_at == sorted(shown_at) and shown_at[0] <= 4
    assert shown_at[-1] == int(log.t[-1] * FRAMES_PER_SECOND)
    for p, first in zip(pieces, shown_at, strict=True):
        if first > 0:
            assert tracks[(p, ".visible")][0] is False


# ---- in a diagram: live activity, recorded ----------------------------------


def test_study_diagram_with_meshcat_records_the_filter_activity():
    scenario = Scenario(sim_duration_s=2.5)
    meshcat = MakeLocalMeshcat()
    study = MakeStudyDiagram(scenario, meshcat=meshcat)
    visualizer = study.diagram.GetSubsystemByName("meshcat_visualizer")
    simulator = Simulator(study.diagram)
    visualizer.StartRecording()
    simulator.AdvanceTo(scenario.sim_duration_s)
    visualizer.PublishRecording()
    tracks = animation_tracks(decode_commands(meshcat.StaticHtml()))
    active = tracks[("/ptsf/sphere0/active", ".visible")]
    idle = tracks[("/ptsf/sphere0/idle", ".visible")]
    assert ("/drake/visualizer/baxter_right_arm/right_tool", ".position") in tracks
    # Compare with the filter's own log of the same run, frame by frame.
    log = study.loggers["diagnostics"].FindLog(simulator.get_context())
    sl = study.safety_filter.diagnostics_slices()["active"]
    times, rows = log.sample_times(), log.data().T[:, sl][:, 0] > 0.5
    agree = 0
    for f, shown in active.items():
        k = int(np.argmin(np.abs(times - f / FRAMES_PER_SECOND)))
        assert idle[f] is (not shown)
        agree += shown == rows[k]
    assert agree >= len(active) - 2  # at most the two switching frames differ
    assert any(active.values()) and not all(active.values())


def _cli(tmp_path, *args, name):
    out = tmp_path / name
    result = subprocess.run(
        [sys.executable, "-m", "ptsf_drake.run", "--quiet", *args,
         "--output-dir", str(out)],
        cwd=tmp_path, stdin=subprocess.DEVNULL, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return out, result.stdout


@pytest.mark.slow  # a Meshcat run through the CLI (4 s)
@pytest.mark.parametrize("fast", [False, True], ids=["live", "fast"])
def test_cli_meshcat_records_the_run_and_stops_serving_at_the_limit(tmp_path, fast):
    scenario = tmp_path / "short.yaml"
    scenario.write_text("sim_duration_s: 0.5\n")
    # Standard input (/dev/null) is not a terminal: the serving after the run
    # ends at --duration-limit, not at its end.
    flags = ["--meshcat", "--scenario", str(scenario), "--duration-limit", "0"]
    flags += ["--fast"] if fast else []
    out, stdout = _cli(tmp_path, *flags, name="meshcat")
    assert re.search(r"Meshcat is serving at http://localhost:\d+", stdout)
    assert "stopped serving: duration limit" in stdout
    # The visualizer only publishes: the run is the one made without it.
    live = np.load(out / "log.npz")
    ref = simulate(Scenario(sim_duration_s=0.5)).arrays()
    assert sorted(live.files) == sorted(ref)
    for name, value in ref.items():
        np.testing.assert_array_equal(live[name], value, err_msg=name)
    commands = decode_commands((out / "replay.html").read_text(encoding="utf-8"))
    tracks = animation_tracks(commands)
    frames = tracks[("/drake/visualizer/baxter_right_arm/right_tool", ".position")]
    assert max(frames) == int(0.5 * FRAMES_PER_SECOND)
    if not fast:  # simulated at real time: the rate is measured and printed
        (rate,) = re.findall(r"achieved real-time rate (\d+\.\d+)", stdout)
        assert 0.5 < float(rate) <= 1.05


# ---- several runs, side by side ------------------------------------------------


def test_comparison_replay_shows_the_runs_side_by_side_under_their_labels(tmp_path):
    logs = {
        "nominal only": simulate(Scenario(filter="none", sim_duration_s=0.5)),
        "PTSf": simulate(Scenario(sim_duration_s=0.75)),
    }
    spacing = 1.5
    html = write_comparison_replay(logs, tmp_path / "compare.html", spacing_m=spacing)
    commands = decode_commands(html.read_text(encoding="utf-8"))
    tracks = animation_tracks(commands)  # one animation: one time slider
    objects = {c["path"] for c in commands if c["type"] == "set_object"}
    assert {"/ptsf/run0/label", "/ptsf/run1/label"} <= objects
    poses = _set_transforms(commands)
    plant = MakeBaxterPlant()
    context = plant.CreateDefaultContext()
    tool = plant.GetFrameByName(TOOL_FRAME).body()
    for i, log in enumerate(logs.values()):
        # Run i, its arm and its obstacles, offset along y by i * spacing.
        offset = np.array([0.0, i * spacing, 0.0])
        for node in (f"/ptsf/run{i}", f"/drake/visualizer/run{i}"):
            np.testing.assert_allclose(poses[node][:3, 3], offset, atol=1e-12)
        assert f"/ptsf/run{i}/sphere0/idle" in objects
        marker = tracks[(f"/ptsf/run{i}/tool_point", ".position")]
        link = tracks[
            (f"/drake/visualizer/run{i}/baxter_right_arm/right_tool", ".position")
        ]
        frames = round(log.t[-1] * FRAMES_PER_SECOND) + 1
        assert sorted(marker) == sorted(link) == list(range(frames))  # from 0: at once
        for f in range(0, frames, 8):
            np.testing.assert_allclose(marker[f], log.p_tool[_tick(log, f)], atol=1e-12)
            plant.SetPositions(context, log.q[_tick(log, f)])
            X_WB = plant.EvalBodyPoseInWorld(context, tool)
            np.testing.assert_allclose(link[f], X_WB.translation(), atol=1e-9)
    with pytest.raises(ConfigurationError, match="empty"):
        write_comparison_replay({}, tmp_path / "none.html")
    with pytest.raises(ConfigurationError, match="spacing_m"):
        write_comparison_replay(logs, tmp_path / "x.html", spacing_m=0.0)


class _FakeClock:
    """Stands for the replay module's ``time``: a clock that advances by
    ``work_s`` at every reading (the drawing between readings) and by the
    requested delay at every ``sleep``, which it records."""

    def __init__(self, work_s):
        self.now, self.work_s, self.wakes = 0.0, work_s, []

    def perf_counter(self):
        self.now += self.work_s
        return self.now

    def sleep(self, delay):
        assert delay > 0
        self.now += delay
        self.wakes.append(self.now)


@pytest.mark.parametrize("rate", [1.0, 0.5])
def test_comparison_played_live_is_paced_at_the_requested_rate(monkeypatch, rate):
    """Live, frame f (simulated time f / fps) is shown no earlier than f /
    (fps rate) after the first: the pacing the code requests, on a clock of
    its own (a wall-clock window would depend on the machine's load)."""
    logs = {
        "PTSf": simulate(Scenario(sim_duration_s=0.3)),
        "none": simulate(Scenario(filter="none", sim_duration_s=0.3)),
    }
    clock = _FakeClock(work_s=1e-4)
    monkeypatch.setattr(replay, "time", clock)
    scenes = RecordComparison(logs, MakeLocalMeshcat(), realtime_rate=rate)
    assert [s.prefix for s in scenes] == ["/ptsf/run0", "/ptsf/run1"]
    frames = round(0.3 * FRAMES_PER_SECOND) + 1
    # Every frame but the first waited for its time, and woke exactly then.
    assert len(clock.wakes) == frames - 1
    start = clock.wakes[0] - 1.0 / (FRAMES_PER_SECOND * rate)
    expected = start + np.arange(1, frames) / (FRAMES_PER_SECOND * rate)
    np.testing.assert_allclose(clock.wakes, expected, rtol=1e-12)
    # A machine slower than the frames: no sleep.
    slow = _FakeClock(work_s=1.0)
    monkeypatch.setattr(replay, "time", slow)
    RecordComparison(logs, MakeLocalMeshcat(), realtime_rate=rate)
    assert slow.wakes == []


# ---- h bars and moved obstacles -----------------------------------------------


def test_replay_bars_show_h_over_its_initial_value(ptsf_replay):
    log, _, commands = ptsf_replay
    tracks = animation_tracks(commands)
    expected = frame_activity(log.t, log.active)
    for j, name in enumerate(log.barrier_names):
        scale = tracks[(f"/ptsf/h_bars/{name}/level/scaled", ".scale")]
        active = tracks[(f"/ptsf/h_bars/{name}/level/scaled/active", ".visible")]
        for f in range(0, len(scale), 3):
            h = log.h[_tick(log, f), j]
            want = np.clip(h / log.h[0, j], BAR_MIN_SCALE, 1.0)
            np.testing.assert_allclose(scale[f], [want, 1.0, 1.0], atol=1e-12)
            assert value_at(active, f) == expected[f, j]
    # The sphere's bar empties as the PTSf holds the tool near it (h -> 0).
    sphere = tracks[("/ptsf/h_bars/sphere0/level/scaled", ".scale")]
    assert min(v[0] for v in sphere.values()) < 0.05


def test_moved_obstacles_are_drawn_where_they_were_moved():
    meshcat = MakeLocalMeshcat()
    scenario = Scenario()
    scene = StudyScene(
        meshcat=meshcat, scenario=scenario, barrier_labels=["sphere0", "plane0"]
    )
    scene.Draw()
    scene.MoveSphere("sphere0", [0.8, -0.3, 0.1], 0.075)
    X = msgpack.unpackb(meshcat._GetPackedTransform("/ptsf/sphere0"))["matrix"]
    np.testing.assert_allclose(np.reshape(X, (4, 4)).T[:3, 3], [0.8, -0.3, 0.1])
    for state in ("idle", "active"):
        scale = msgpack.unpackb(
            meshcat._GetPackedProperty(f"/ptsf/sphere0/{state}", "scale")
        )["value"]
        np.testing.assert_allclose(scale, [0.5] * 3)  # 0.075 / 0.15
    scene.MovePlane("plane0", 0.02)
    X = np.reshape(
        msgpack.unpackb(meshcat._GetPackedTransform("/ptsf/plane0"))["matrix"], (4, 4)
    ).T
    top = X[:3, 3] + X[:3, 2] * 0.5 * TABLE_THICKNESS_M
    assert top[2] == pytest.approx(0.02, abs=1e-12)  # the top face on z = 0.02
    with pytest.raises(ConfigurationError, match="plane0"):
        scene.MoveSphere("plane0", [0, 0, 0], 0.1)
    with pytest.raises(ConfigurationError, match="radius_m"):
        scene.MoveSphere("sphere0", [0, 0, 0], 0.0)


def test_method_labels_name_the_method_and_its_own_gain_only():
    assert method_label("ptsf", rho=4.0, c=1.2) == "PTSf (c = 1.2)"
    assert method_label("esf", rho=1.5, c=1.2) == "ESf (rho = 1.5)"
    assert method_label("none", rho=1.5, c=1.2) == "nominal, no filter"
    assert method_label("ptsf") == "PTSf" and method_label("esf") == "ESf"
    with pytest.raises(ConfigurationError, match="filter='cbf'"):
        method_label("cbf")
