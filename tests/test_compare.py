"""The comparison machinery on synthetic data: jerk, windows, tables,
classification of the height study, figures and the CLI's bad arguments.

No closed-loop simulation here (those are in test_paper_claims.py).
"""

import csv
import io
from types import SimpleNamespace

import matplotlib.colors as mcolors
import numpy as np
import pytest

from ptsf_drake.baxter import plots
from ptsf_drake.baxter.compare import (
    ESF_HIGH,
    PAPER_METHODS,
    PTSF,
    MethodRun,
    comparison_rows,
    format_markdown,
    peak_jerk_between,
)
from ptsf_drake.baxter.diagram import MakeControllerPlant
from ptsf_drake.baxter.height_study import classify, sweep_values
from ptsf_drake.baxter.metrics import (
    commanded_acceleration,
    jerk_summary,
    joint_jerk,
    peak_jerk_in_window,
)
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.outputs import csv_text
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import RobotTerms
from ptsf_drake.run import main

PERIOD_S = 1e-3


def _fake_log(t, **arrays):
    """The fields of a SimulationLog that the metrics and plots read."""
    n = 7
    base = {
        "t": t,
        "q": np.zeros((t.size, n)),
        "v": np.zeros((t.size, n)),
        "q_desired": np.zeros((t.size, n)),
        "tau_safe": np.zeros((t.size, n)),
        "delta_tau_norm": np.zeros(t.size),
        "p_tool": np.zeros((t.size, 3)),
        "p_tool_desired": np.zeros((t.size, 3)),
        "scenario": Scenario(),
    }
    base.update(arrays)
    return SimpleNamespace(**base)


# ---- jerk ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def test_jerk_inverts_eq_28_and_differences_at_the_control_rate(plant):
    # q(t) quartic: the exact jerk is 6 c3 + 24 c4 t, and the backward
    # difference of the acceleration at t_k is the jerk at t_k - period/2.
    rng = np.random.default_rng(1)
    t = np.arange(200) * PERIOD_S
    q0 = np.array([-0.4, -0.5, 0.9, 1.3, -0.8, 1.2, -0.5])
    c3, c4 = rng.uniform(-2, 2, 7), rng.uniform(-5, 5, 7)
    q = q0 + np.outer(t**3, c3) + np.outer(t**4, c4)
    v = np.outer(3 * t**2, c3) + np.outer(4 * t**3, c4)
    acc = np.outer(6 * t, c3) + np.outer(12 * t**2, c4)
    terms = RobotTerms(plant)
    tau = np.empty_like(q)
    for k in range(t.size):  # inverse dynamics: tau = M acc + C v + G + F
        terms.Update(q[k], v[k], kinematics=False)
        tau[k] = terms.actuation_inverse @ (terms.M @ acc[k] + terms.bias)
    log = _fake_log(t, q=q, v=v, tau_safe=tau)
    nu = commanded_acceleration(log, plant)
    np.testing.assert_allclose(nu, acc, atol=1e-8)
    t_j, jerk = joint_jerk(log, nu)
    np.testing.assert_array_equal(t_j, t[1:])
    exact = 6 * c3 + np.outer(24 * (t_j - PERIOD_S / 2), c4)
    np.testing.assert_allclose(jerk, exact, atol=1e-4)


def test_commanded_acceleration_defaults_to_the_runs_controller_model(plant):
    """With model mismatch, eq. 28 is inverted on the controller's model (the
    one the filter solved with), not on the bare arm."""
    scenario = Scenario(controller_damping_scale=0.5, controller_payload_kg=0.4)
    model = MakeControllerPlant(0.5, 0.4)
    rng = np.random.default_rng(2)
    t = np.arange(5) * PERIOD_S
    q = np.array([-0.4, -0.5, 0.9, 1.3, -0.8, 1.2, -0.5]) + rng.uniform(-0.2, 0.2, 7)
    q, v, acc = (
        np.tile(q, (5, 1)),
        rng.uniform(-1, 1, (5, 7)),
        rng.uniform(-3, 3, (5, 7)),
    )
    terms = RobotTerms(model)
    tau = np.empty_like(q)
    for k in range(t.size):
        terms.Update(q[k], v[k], kinematics=False)
        tau[k] = terms.actuation_inverse @ (terms.M @ acc[k] + terms.bias)
    log = _fake_log(t, q=q, v=v, tau_safe=tau, scenario=scenario)
    np.testing.assert_allclose(commanded_acceleration(log), acc, atol=1e-8)
    bare = commanded_acceleration(log, plant)
    assert np.abs(bare - acc).max() > 0.1  # the payload is not negligible


def test_peak_jerk_counts_only_ticks_where_the_filter_acts_before_the_turn():
    t = np.arange(6001) * PERIOD_S  # T = 6 s: the window ends at 3 s
    active = (t > 1.0) & (t < 4.0)
    log = _fake_log(t, delta_tau_norm=np.where(active, 1.0, 0.0))
    jerk = np.zeros((t.size - 1, 7))
    jerk[int(0.5 / PERIOD_S) - 1, 2] = 100.0  # before activation: ignored
    jerk[int(3.5 / PERIOD_S) - 1, 4] = -50.0  # after T/2: ignored
    jerk[int(2.0 / PERIOD_S) - 1, 6] = -7.0  # counted (|.|)
    jerk[int(1.5 / PERIOD_S) - 1, 0] = 3.0
    assert peak_jerk_in_window(log, jerk) == 7.0
    assert peak_jerk_in_window(log, jerk, end_s=np.inf) == 50.0
    quiet = _fake_log(t)
    assert peak_jerk_in_window(quiet, jerk) is None


def test_filter_jerk_needs_a_paired_run_with_the_same_ticks(plant):
    t = np.arange(10) * PERIOD_S
    log = _fake_log(t, q=np.tile([0.0, -0.5, 0.9, 1.3, -0.8, 1.2, 0.0], (10, 1)))
    nu = np.zeros((10, 7))
    with pytest.raises(ValueError, match="shape"):
        jerk_summary(log, nu, nominal_jerk=np.zeros((5, 7)))


# ---- the table ------------------------------------------------------------------


def _fake_run(method, **summary):
    s = {
        "min_sphere_distance_m": 1e-4,
        "min_table_gap_m": 2e-4,
        "final_table_gap_m": 3e-4,
        "final_tool_error_m": 4e-4,
        "final_joint_error_deg": [0.0, -0.7, 0.1, 0.0, 0.0, 0.0, 0.0],
        "activation_time_s": 1.5,
        "peak_early_jerk_rad_s3": 1.25,
        "max_abs_torque_nm": [4.0, 42.0, 13.0, 10.0, 0.3, 0.3, 0.2],
        "qp_failures": 0,
    }
    s.update(summary)
    beyond = np.zeros((3, 7))
    beyond[1, 4] = -7.5  # half of joint 5's 15 N m
    return MethodRun(method, None, s, None, None, beyond)


def test_table_converts_units_and_marks_missing_values():
    runs = {
        "ptsf": _fake_run(PTSF, peak_early_filter_jerk_rad_s3=0.5),
        "esf_high": _fake_run(ESF_HIGH, activation_time_s=None),
    }
    rows = comparison_rows(runs)
    parsed = list(csv.DictReader(io.StringIO(csv_text(rows))))
    assert [r["method"] for r in parsed] == ["ptsf", "esf_high"]
    assert float(parsed[0]["min_sphere_distance_mm"]) == pytest.approx(0.1)
    assert float(parsed[0]["tool_error_at_T_mm"]) == pytest.approx(0.4)
    assert float(parsed[0]["max_joint_error_at_T_deg"]) == pytest.approx(0.7)
    assert parsed[0]["joint_of_max_error"] == "2"
    assert float(parsed[0]["peak_torque_nm"]) == 42.0
    assert float(parsed[0]["peak_torque_beyond_gravity_fraction"]) == 0.5
    assert parsed[1]["activation_time_s"] == ""
    assert parsed[1]["peak_early_filter_jerk_rad_s3"] == ""
    md = format_markdown(rows, runs).splitlines()
    assert md[0] == f"| figure of merit | {PTSF.label} | {ESF_HIGH.label} |"
    assert len(md) == 2 + len(rows[0]) - 1  # one line per figure of merit
    assert "| activation (s) | 1.500 | n/a |" in md


def test_peak_jerk_between_takes_every_tick_of_the_window():
    t = np.arange(1, 6001) * 1e-3
    jerk = np.zeros((t.size, 7))
    jerk[3399, 2] = -9.0  # t = 3.400: in
    jerk[3999, 4] = 50.0  # t = 4.000: out
    jerk[3700, 6] = 4.0
    run = MethodRun(PTSF, None, {}, t, jerk, None)
    assert peak_jerk_between(run, 3.4, 4.0) == 9.0
    assert peak_jerk_between(run, 3.5, 4.0) == 4.0
    assert peak_jerk_between(run, 7.0, 8.0) is None


def test_every_method_has_its_own_colour():
    colours = [m.colour for m in PAPER_METHODS]
    assert len(set(colours)) == len(colours)


# ---- the height study --------------------------------------------------------------


def _path_log(z_of_y, reach_goal=True):
    """A tool moving along y past the default sphere (centre y = -0.42)."""
    sc = Scenario()
    t = np.arange(6001) * PERIOD_S
    y = np.linspace(-0.70, -0.15, t.size)
    p = np.stack([np.full_like(y, 0.70), y, z_of_y(y)], axis=1)
    goal = p.copy()
    if not reach_goal:
        p[t > 3.0] = p[int(3.0 / PERIOD_S)]
    return _fake_log(t, p_tool=p, p_tool_desired=goal, scenario=sc)


def test_classify_under_over_and_stuck():
    c_z = Scenario().spheres[0].center_m[2]
    under = classify(_path_log(lambda y: np.full_like(y, c_z - 0.16)))
    assert under["outcome"] == "under"
    assert under["crossing_dz_m"] == pytest.approx(-0.16)
    assert under["crossing_time_s"] == pytest.approx(
        (0.70 - 0.42) / 0.55 * 6.0, abs=2e-3
    )
    over = classify(_path_log(lambda y: np.full_like(y, c_z + 0.16)))
    assert over["outcome"] == "over"
    stuck = _path_log(lambda y: np.full_like(y, c_z + 0.16), reach_goal=False)
    assert classify(stuck)["outcome"] == "stuck"


def test_sweep_values_cover_the_range_and_the_papers_cases():
    v = sweep_values(0.01)
    assert v[0] == 0.0 and v[-1] == pytest.approx(-0.15)
    assert -0.12 in v and -0.067 in v
    assert np.all(np.diff(v) < 0)
    assert len(v) == 16 + 1  # 0, -0.01, ..., -0.15 and -0.067
    with pytest.raises(ConfigurationError, match="step"):
        sweep_values(0.0)


# ---- figures ------------------------------------------------------------------------


def _series():
    t = np.arange(3001) * 2e-3
    out = []
    for i, m in enumerate(PAPER_METHODS):
        p = np.stack([0.7 + 0 * t, -0.7 + 0.09 * t, 0.1 * np.sin(t) + 0.01 * i], 1)
        log = _fake_log(
            t,
            q=np.outer(np.sin(t), np.arange(7) * 0.1 + i * 0.01),
            tau_safe=np.outer(np.cos(t), np.arange(7)),
            delta_tau_norm=np.where(t > 1 + i * 0.3, 1.0, 0.0),
            p_tool=p,
            p_tool_desired=p,
        )
        jerk = np.ones((t.size - 1, 7)) * (i + 1)
        out.append(plots.Series(m.label, m.colour, log, t[1:], jerk))
    return out


@pytest.mark.slow  # every figure of four runs (2-3 s each)
@pytest.mark.parametrize(
    "make",
    [
        plots.plot_tool_path,
        plots.plot_distance,
        plots.plot_filter_torque,
        plots.plot_joints,
        plots.plot_errors,
        lambda s: plots.plot_torques(s, [50.0] * 4 + [15.0] * 3),
        plots.plot_jerk,
    ],
)
def test_each_method_is_drawn_in_its_colour_in_every_figure(make, tmp_path):
    series = _series()
    fig = make(series)
    colour_of = {s.label: mcolors.to_rgba(s.colour) for s in series}
    seen = set()
    for ax in fig.axes:
        for line in ax.get_lines():
            if line.get_label() in colour_of:
                assert mcolors.to_rgba(line.get_color()) == colour_of[line.get_label()]
                seen.add(line.get_label())
    assert seen == set(colour_of)
    paths = plots.save_figure(fig, tmp_path, "f", ("png", "svg"))
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert b"<svg" in paths[1].read_bytes()[:500]


# ---- the CLI --------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--compare", "--filter", "esf"], "--filter"),
        (["--compare", "--rho", "2"], "--rho"),
        (["--height-study", "--sphere-dz", "-0.1"], "--sphere-dz"),
        (["--height-study", "--dz-step", "0"], "step"),
    ],
)
def test_bad_study_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--output-dir", str(tmp_path / "out"), "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "out").exists()
