"""The interactive session, scripted: the controls are clicked through Meshcat itself.

No browser: each click or slider move is the message a browser sends over
Meshcat's websocket, handed to Meshcat's own message handler
(``Meshcat._InjectWebsocketMessage``, Drake's testing hook), so the session
reads it with ``GetButtonClicks`` / ``GetSliderValue`` as it would a real one
(tests/test_replay_browser.py clicks the real page).
"""

import io
import json
import os
import pty
import re
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

from ptsf_drake.baxter.interactive import (
    ENDED_BY_DURATION_LIMIT,
    ENDED_BY_SIGTERM,
    ENDED_BY_STDIN,
    FILTER_CHOICES,
    QUIT,
    RESTART,
    SPHERE_RADIUS,
    SPHERE_X,
    SPHERE_Y,
    SPHERE_Z,
    TABLE_HEIGHT,
    InteractiveSession,
    filter_button,
    run_interactive,
    stop_conditions,
)
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate, tool_positions
from ptsf_drake.baxter.visualization import MakeLocalMeshcat
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.run import main

FAST = 1e3
"""A target real-time rate the simulator never reaches: unpaced."""
FIELDS = ("t", "q", "v", "tau_nominal", "tau_safe", "h", "hdot", "active", "p_tool")


def click(meshcat, name: str) -> None:
    meshcat._InjectWebsocketMessage(msgpack.packb({"type": "button", "name": name}))


def slide(meshcat, name: str, value: float) -> None:
    meshcat._InjectWebsocketMessage(
        msgpack.packb({"type": "slider", "name": name, "value": value})
    )


def translation(meshcat, path: str) -> np.ndarray:
    matrix = msgpack.unpackb(meshcat._GetPackedTransform(path))["matrix"]
    return np.reshape(matrix, (4, 4)).T[:3, 3]


def assert_same_run(log, ref):
    """``log`` is the first ticks of ``ref``, to the last bit."""
    k = log.t.size
    assert 0 < k <= ref.t.size
    for name in FIELDS:
        np.testing.assert_array_equal(
            getattr(log, name), getattr(ref, name)[:k], err_msg=name
        )


@pytest.fixture(scope="module")
def meshcat():
    return MakeLocalMeshcat()


@pytest.fixture(scope="module")
def short_runs():
    """The fast runs the sessions must reproduce, 0.4 s of each filter."""
    base = Scenario(sim_duration_s=0.4)
    return base, {
        choice: simulate(base.replace(**changes))
        for choice, changes in FILTER_CHOICES.items()
    }


def test_a_session_at_real_time_is_the_fast_run(meshcat, short_runs):
    # Quit once the run is over, however long it took (a loaded machine
    # simulates slower than real time); the wall-time limit only a safety net.
    base, runs = short_runs
    session = InteractiveSession(base, meshcat=meshcat, realtime_rate=1.0)
    poll = session.PollControls
    session.PollControls = lambda: poll() or not session.running
    try:
        result = session.Run(duration_limit_s=300.0)
    finally:
        session.Close()
    assert result.ended_by != ENDED_BY_DURATION_LIMIT
    assert result.log.t.size == runs["PTSf"].t.size
    assert_same_run(result.log, runs["PTSf"])
    # Paced by the wall clock: never faster than real time (at any load; a
    # loaded machine may be slower).
    assert 0 < result.realtime_rate <= 1.05, result.realtime_rate


def test_restart_goes_back_to_t0_and_runs_the_same_task(meshcat, short_runs):
    base, runs = short_runs
    session = InteractiveSession(base, meshcat=meshcat, realtime_rate=FAST)
    try:
        for _ in range(150):
            assert not session.PollControls()
            session.Advance()
        assert session.context.get_time() == pytest.approx(0.150)
        click(meshcat, RESTART)
        assert not session.PollControls()
        assert session.context.get_time() == 0.0
        assert session.events == [RESTART] and session.restarts == 1
        while session.running:
            session.PollControls()
            session.Advance()
        result = session.Finish()
    finally:
        session.Close()
    # The run after the restart is a whole run, not the rest of the first one.
    assert result.log.t.size == runs["PTSf"].t.size
    assert_same_run(result.log, runs["PTSf"])
    assert result.log.tick_durations_s.size == result.log.t.size


@pytest.mark.parametrize("choice", ["ESf rho=1.5", "none"])
def test_filter_button_switches_the_method_from_t0(meshcat, short_runs, choice):
    base, runs = short_runs
    session = InteractiveSession(base, meshcat=meshcat, realtime_rate=FAST)
    try:
        for _ in range(100):
            session.Advance()
        click(meshcat, filter_button(choice))
        session.PollControls()
        assert session.context.get_time() == 0.0
        assert session.choice == choice
        for key, value in FILTER_CHOICES[choice].items():
            assert getattr(session.scenario, key) == value
        while session.running:
            session.PollControls()
            session.Advance()
        result = session.Finish()
    finally:
        session.Close()
    assert result.summary["filter"] == FILTER_CHOICES[choice]["filter"]
    assert_same_run(result.log, runs[choice])
    assert result.log.barrier_names == runs[choice].barrier_names
    # The replay is of the run with that filter.
    assert result.replay_html.count("set_animation") >= 1
    with pytest.raises(ConfigurationError, match="choice='cbf'"):
        session.SwitchFilter("cbf")


def test_sliders_move_the_drawn_obstacles_within_one_control_period(meshcat):
    session = InteractiveSession(
        Scenario(sim_duration_s=0.2), meshcat=meshcat, realtime_rate=FAST
    )
    try:
        np.testing.assert_allclose(
            translation(meshcat, "/ptsf/sphere0"), [0.70, -0.42, 0.23]
        )
        for _ in range(50):
            session.Advance()
        values = {SPHERE_X: 0.8, SPHERE_Y: -0.3, SPHERE_Z: 0.1, SPHERE_RADIUS: 0.075}
        for name, value in values.items():
            slide(meshcat, name, value)
        slide(meshcat, TABLE_HEIGHT, -0.08)
        ticks = round(session.context.get_time() / 1e-3)
        session.PollControls()  # the read of one control period
        assert round(session.context.get_time() / 1e-3) == ticks
        np.testing.assert_allclose(
            translation(meshcat, "/ptsf/sphere0"), [0.8, -0.3, 0.1]
        )
        scale = msgpack.unpackb(
            meshcat._GetPackedProperty("/ptsf/sphere0/idle", "scale")
        )["value"]
        np.testing.assert_allclose(scale, [0.5] * 3)  # 0.075 m / 0.15 m
        table = translation(meshcat, "/ptsf/plane0")
        assert table[2] == pytest.approx(-0.08 - 0.01)  # top face at -0.08 m
        assert session.slider_values()[TABLE_HEIGHT] == pytest.approx(-0.08)
        # A restart keeps the obstacles where the sliders put them.
        click(meshcat, RESTART)
        session.PollControls()
        np.testing.assert_allclose(
            translation(meshcat, "/ptsf/sphere0"), [0.8, -0.3, 0.1]
        )
    finally:
        session.Close()


def _tool(session) -> np.ndarray:
    """The tool point, from the plant's state now."""
    study = session.study
    q = study.plant.GetPositions(study.plant.GetMyContextFromRoot(session.context))
    return tool_positions(study.controller_plant, q[None, :])[0]


def _tool_h(session, center, radius):
    """h of a sphere (center, radius) at the tool now."""
    return float(np.sum((_tool(session) - center) ** 2) - radius**2)


def test_sliders_change_the_filters_rows_within_one_control_period(meshcat):
    session = InteractiveSession(
        Scenario(sim_duration_s=0.3), meshcat=meshcat, realtime_rate=FAST
    )
    try:
        sf = session.study.safety_filter
        sl = sf.diagnostics_slices()["h"]
        for _ in range(100):
            session.Advance()
        old = ([0.70, -0.42, 0.23], 0.15)
        new = ([0.62, -0.62, 0.10], 0.06)  # near the tool (at A, t = 0.1 s)
        for name, value in zip((SPHERE_X, SPHERE_Y, SPHERE_Z), new[0], strict=True):
            slide(meshcat, name, value)
        slide(meshcat, SPHERE_RADIUS, new[1])
        slide(meshcat, TABLE_HEIGHT, -0.08)
        session.PollControls()
        ctx = sf.GetMyContextFromRoot(session.context)
        got = sf.GetObstacleParameters(ctx, "sphere0")
        np.testing.assert_allclose(got["center_m"], new[0])
        assert got["radius_m"] == pytest.approx(new[1])
        assert sf.GetObstacleParameters(ctx, "plane0")["offset_m"] == -0.08
        session.Advance()  # one control period: the filter's next tick
        h = sf.get_diagnostics_output_port().Eval(ctx)[sl]
        h_new, h_old = _tool_h(session, *new), _tool_h(session, *old)
        assert abs(h_new - h_old) > 0.01  # the two geometries are far apart
        assert h[0] == pytest.approx(h_new, abs=1e-3)  # the tool moved < 1 mm
        z = _tool(session)[2]
        assert h[1] == pytest.approx(z + 0.08, abs=1e-3)  # z - offset, the new one
    finally:
        session.Close()


@pytest.mark.slow  # real time (6 s)
def test_the_arm_stays_safe_when_the_sphere_is_pushed_into_its_path(meshcat):
    """The sphere starts out of the way; at 0.8 s a slider pushes it onto the
    reference path. The PTSf dodges it; the nominal alone goes through it."""
    center, radius = np.array([0.70, -0.42, 0.23]), 0.15
    mins = {}
    for choice in ("PTSf", "none"):
        scenario = Scenario().replace(**FILTER_CHOICES[choice])
        scenario.spheres[0].center_m[0] = 1.05  # away from the path
        session = InteractiveSession(scenario, meshcat=meshcat, realtime_rate=FAST)
        try:
            while session.running:
                if session.context.get_time() == pytest.approx(0.8):
                    slide(meshcat, SPHERE_X, center[0])
                    session.PollControls()
                session.Advance()
            result = session.Finish()
            log = result.log
        finally:
            session.Close()
        after = log.t >= 0.8
        d = np.linalg.norm(log.p_tool[after] - center, axis=1) - radius
        mins[choice] = float(d.min())
        # summary.json measures the sphere where the slider had it at each tick.
        start = np.array([1.05, center[1], center[2]])
        d_before = np.linalg.norm(log.p_tool[~after] - start, axis=1) - radius
        summary = result.summary
        assert summary["min_sphere_distance_m"] == pytest.approx(
            min(d.min(), d_before.min()), abs=1e-12
        )
        assert summary["safety_margin_m"] <= summary["min_sphere_distance_m"]
        history = summary["obstacle_history"]
        assert [h["t_s"] for h in history] == pytest.approx([0.0, 0.8])
        assert history[1][SPHERE_X] == pytest.approx(center[0])
        if choice == "PTSf":
            assert log.qp_failures == 0
            tool_error = np.linalg.norm(log.p_tool[-1] - log.p_tool_desired[-1])
            assert tool_error < 3e-3  # it still reaches the goal
    assert mins["none"] < -0.05  # the nominal goes through the pushed sphere
    assert mins["PTSf"] > -0.5e-3


def test_a_restart_onto_an_obstacle_is_refused_and_the_session_goes_on(meshcat):
    session = InteractiveSession(
        Scenario(sim_duration_s=0.1), meshcat=meshcat, realtime_rate=FAST
    )
    try:
        slide(meshcat, TABLE_HEIGHT, 0.02)  # above the tool's start (z = 0)
        session.PollControls()
        click(meshcat, RESTART)
        session.PollControls()  # t = 0 with the table on the tool: refused
        assert session.events[-1].startswith("refused: the initial state is not")
        assert session.slider_values()[TABLE_HEIGHT] == pytest.approx(-0.05)
        assert meshcat.GetSliderValue(TABLE_HEIGHT) == pytest.approx(-0.05)
        sf = session.study.safety_filter
        ctx = sf.GetMyContextFromRoot(session.context)
        assert sf.GetObstacleParameters(ctx, "plane0")["offset_m"] == -0.05
        while session.running:
            session.Advance()
        assert session.Finish().log.h.min() > 0
    finally:
        session.Close()


def test_sliders_leave_the_scenarios_obstacles_exact_until_moved(meshcat):
    scenario = Scenario(sim_duration_s=0.1)
    scenario.spheres[0].center_m[2] += -0.067  # Fig. 10's; not on a 5 mm step
    session = InteractiveSession(scenario, meshcat=meshcat, realtime_rate=FAST)
    try:
        session.PollControls()
        assert meshcat.GetSliderValue(SPHERE_Z) == pytest.approx(0.165)  # rounded
        assert translation(meshcat, "/ptsf/sphere0")[2] == pytest.approx(0.163)
        assert session.slider_values()[SPHERE_Z] == pytest.approx(0.163)
    finally:
        session.Close()


def test_quit_and_the_duration_limit_end_the_session_and_write_it(
    meshcat, tmp_path, short_runs
):
    _, runs = short_runs
    click_at_start = InteractiveSession(
        Scenario(sim_duration_s=0.4), meshcat=meshcat, realtime_rate=FAST
    )
    click(meshcat, QUIT)
    result = click_at_start.Run(duration_limit_s=10.0)
    click_at_start.Close()
    assert result.events == [QUIT] and result.log.t.size == 1  # stopped at t = 0
    # The limit is wall time: 0.25 s at real time is about 0.25 s of the task.
    result = run_interactive(
        Scenario(sim_duration_s=0.4),
        meshcat=meshcat,
        duration_limit_s=0.25,
        output_dir=tmp_path / "session",
    )
    t_end = result.log.t[-1]
    assert 0.1 < t_end < 0.3, t_end
    assert_same_run(result.log, runs["PTSf"])
    out = tmp_path / "session"
    assert sorted(p.name for p in out.iterdir()) == [
        "log.npz",
        "replay.html",
        "summary.json",
    ]
    np.testing.assert_array_equal(np.load(out / "log.npz")["q"], result.log.q)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["sim_duration_s"] == pytest.approx(t_end)
    assert meshcat.GetButtonNames() == [] and meshcat.GetSliderNames() == []
    with pytest.raises(ConfigurationError, match="duration_limit_s"):
        run_interactive(Scenario(), meshcat=meshcat, duration_limit_s=-1.0)


def _run_cli(tmp_path, *args):
    return subprocess.run(
        [sys.executable, "-m", "ptsf_drake.run", "--quiet", *args],
        cwd=tmp_path, stdin=subprocess.DEVNULL, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip


def _popen_cli(tmp_path, *args, stdin=subprocess.DEVNULL):
    return subprocess.Popen(
        [sys.executable, "-m", "ptsf_drake.run", "--quiet", *args],
        cwd=tmp_path, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


def _read_until(process, needle: str, timeout_s: float = 120.0) -> str:
    """stdout's lines up to the first one holding ``needle``."""
    lines = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break  # the process ended
        lines.append(line)
        if needle in line:
            return "".join(lines)
    process.kill()
    raise AssertionError(f"no {needle!r} in stdout: {''.join(lines)}")


def _simulated_s(out) -> float:
    return float(np.load(out / "log.npz")["t"][-1])


@pytest.mark.slow  # real time (10 s)
def test_cli_interactive_on_dev_null_runs_until_the_duration_limit(tmp_path):
    """Standard input at its end (``< /dev/null``) is not a quit: the session
    simulates until --duration-limit, says so at start, and writes the run."""
    out = tmp_path / "session"
    result = _run_cli(
        tmp_path, "--interactive", "--duration-limit", "2", "--output-dir", str(out)
    )
    assert result.returncode == 0, result.stderr
    assert re.search(r"Meshcat is serving at http://localhost:\d+", result.stdout)
    assert "standard input is not a terminal: not read" in result.stdout
    assert "2 s of wall time (--duration-limit)" in result.stdout
    assert "ended by duration limit" in result.stdout
    assert (out / "replay.html").stat().st_size > 100_000
    # The wall-time limit at real time: the simulator's clock starts when it is
    # initialised, a little before the limit's, so it may be a few ms ahead.
    assert 0.5 < _simulated_s(out) <= 2.0 + 0.05


@pytest.mark.slow  # real time (8 s)
def test_cli_interactive_ends_cleanly_at_sigterm_and_writes_the_run(tmp_path):
    """No terminal and no limit: the session runs until SIGTERM, which ends it
    like Quit (exit status 0, the run written)."""
    out = tmp_path / "session"
    process = _popen_cli(tmp_path, "--interactive", "--output-dir", str(out))
    try:
        start = _read_until(process, "the session ends at")
        assert "SIGTERM" in start and "not a terminal" in start
        time.sleep(1.5)
        assert process.poll() is None  # still simulating (no limit ends it)
        process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert "ended by SIGTERM" in stdout
    assert sorted(p.name for p in out.iterdir()) == [
        "log.npz",
        "replay.html",
        "summary.json",
    ]
    # It simulated until the signal, at whatever speed the machine allowed.
    assert _simulated_s(out) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["sim_duration_s"] == pytest.approx(_simulated_s(out))


@pytest.mark.slow  # real time (4 s)
def test_cli_interactive_on_a_terminal_quits_at_enter(tmp_path):
    """On a terminal (a pseudo-terminal here) Enter ends the session."""
    controller, terminal = pty.openpty()
    out = tmp_path / "session"
    process = _popen_cli(
        tmp_path,
        "--interactive",
        "--duration-limit",
        "60",
        "--output-dir",
        str(out),
        stdin=terminal,
    )
    os.close(terminal)
    try:
        start = _read_until(process, "the session ends at")
        assert "Enter or end of input here" in start
        time.sleep(0.5)
        os.write(controller, b"\n")
        stdout, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
        os.close(controller)
    assert process.returncode == 0, stderr
    assert "ended by Enter or end of input" in stdout
    assert _simulated_s(out) < 30.0  # well before the limit


class _Stdin(io.StringIO):
    """A standard input at its end that is (or is not) a terminal."""

    def __init__(self, terminal: bool):
        super().__init__("")
        self.terminal = terminal

    def isatty(self) -> bool:
        return self.terminal


@pytest.mark.parametrize("terminal", [True, False], ids=["terminal", "no_terminal"])
def test_a_session_reads_standard_input_only_on_a_terminal(
    meshcat, monkeypatch, terminal
):
    """At the end of input: a terminal's (Ctrl-D) ends the session at once;
    another's is not read, and the duration limit ends it."""
    monkeypatch.setattr(sys, "stdin", _Stdin(terminal))
    expected = stop_conditions(0.3, watch_stdin=True)
    assert ("Enter or end of input here" in expected) == terminal
    session = InteractiveSession(
        Scenario(sim_duration_s=0.4), meshcat=meshcat, realtime_rate=1.0
    )
    try:
        result = session.Run(duration_limit_s=0.3, watch_stdin=True)
    finally:
        session.Close()
    if terminal:
        assert result.ended_by == ENDED_BY_STDIN
        assert result.log.t[-1] < 0.1
    else:
        assert result.ended_by == ENDED_BY_DURATION_LIMIT
        assert result.log.t[-1] > 0.1


def test_sigterm_ends_a_session_and_restores_the_handler(meshcat):
    """SIGTERM in mid-run ends it like Quit (its log up to then); the previous
    handler is back afterwards."""
    previous = signal.getsignal(signal.SIGTERM)
    session = InteractiveSession(
        Scenario(sim_duration_s=60.0), meshcat=meshcat, realtime_rate=1.0
    )
    timer = threading.Timer(0.4, os.kill, (os.getpid(), signal.SIGTERM))
    try:
        timer.start()
        result = session.Run(duration_limit_s=20.0)
    finally:
        timer.cancel()
        session.Close()
    assert result.ended_by == ENDED_BY_SIGTERM
    assert 0.1 < result.log.t[-1] < 10.0
    assert signal.getsignal(signal.SIGTERM) is previous


@pytest.mark.slow  # real time (19 s)
def test_cli_meshcat_keeps_serving_without_a_terminal_until_sigterm(tmp_path):
    """``--meshcat`` serves after the run: without a terminal not until the
    end of /dev/null (at once) but until SIGTERM, or --duration-limit."""
    args = ["--meshcat", "--fast", "--sim-duration", "0.2"]
    process = _popen_cli(tmp_path, *args, "--output-dir", str(tmp_path / "a"))
    try:
        start = _read_until(process, "keeps serving")
        assert "not a terminal" in start
        time.sleep(1.0)
        assert process.poll() is None  # still serving
        process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert "stopped serving: SIGTERM" in stdout
    began = time.monotonic()
    result = _run_cli(
        tmp_path, *args, "--duration-limit", "1", "--output-dir", str(tmp_path / "b")
    )
    assert result.returncode == 0, result.stderr
    assert "stopped serving: duration limit" in result.stdout
    assert time.monotonic() - began > 1.0
    assert (tmp_path / "b" / "replay.html").exists()


@pytest.mark.parametrize(
    "flags", [["--duration-limit", "2"], ["--interactive", "--compare"]]
)
def test_cli_rejects_the_interactive_flags_out_of_place(flags, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--quiet", *flags])
    assert exit_.value.code == 2
    assert "--interactive" in capsys.readouterr().err


def test_a_robust_session_is_the_robust_fast_run(meshcat):
    """The session builds the study's own diagram: with ``robust`` the
    observer, margin and limits are there, and the run is the fast one."""
    base = Scenario(robust=True, sim_duration_s=0.4)
    session = InteractiveSession(base, meshcat=meshcat, realtime_rate=1.0)
    try:
        assert session.interactive.study.observer is not None
        result = session.Run(duration_limit_s=0.5)
    finally:
        session.Close()
    assert_same_run(result.log, simulate(base))
