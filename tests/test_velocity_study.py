"""The Baxter study on a velocity-commanded arm (``--command velocity``): the
velocity nominal, the filter between it and the arm's PD servo, safety at
every tick, the table at T, and the PTSf against the ESf as in the paper."""

import json

import numpy as np
import pytest

from ptsf_drake.baxter import compare, plots
from ptsf_drake.baxter.metrics import plane_gaps, sphere_distances
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.velocity_study import (
    ACCELERATION_LIMIT_RAD_S2,
    ACTIVATION_THRESHOLD_RAD_S,
    SERVO_BANDWIDTH_RAD_S,
    delta_v_norm,
    simulate_velocity,
    summarize_velocity,
)
from ptsf_drake.nominal import PrescribedTimeVelocityController
from ptsf_drake.run import _parser, main
from ptsf_drake.schedules import PrescribedTimeSchedule

SLOW = pytest.mark.slow  # a full 6-s closed-loop simulation (~9-16 s)

TABLE_AT_T_M = 2e-3
"""The table is reached at T: a gap of at most 2 mm (the torque PTSf's test)."""


@pytest.fixture(scope="module")
def ptsf():
    """The paper's PTSf run, velocity-commanded, to T."""
    log = simulate_velocity(Scenario(filter="ptsf"))
    return log, summarize_velocity(log)


@pytest.fixture(scope="module")
def esf_low():
    """The low-gain ESf (rho = 1.5), velocity-commanded, to T."""
    log = simulate_velocity(Scenario(filter="esf", rho=1.5))
    return log, summarize_velocity(log)


# ---- the nominal ------------------------------------------------------------


def test_velocity_nominal_drives_the_error_down_at_the_prescribed_rate():
    """Followed exactly, ``v_nom = v_d - k m(t) e`` gives ``e(t) = e(0)
    exp(-k int_0^t m)`` (``first_order_bound``: ``exp(k T (1 - mu1))``
    before the saturation): RK4 on ``qdot = v_nom`` against it, with a
    reference moving at constant velocity."""
    schedule = PrescribedTimeSchedule(T=6.0, c=1.0, mu2_max=6.25, blend=2.5)
    dut = PrescribedTimeVelocityController(num_positions=2, schedule=schedule)
    v_d = np.array([0.3, -0.2])

    def qdot(t, q):
        return dut.CalcVelocity(t, q, v_d * t, v_d)

    e0 = np.array([0.1, -0.05])
    q, t, h = e0.copy(), 0.0, 1e-3
    checks = {2.0: None, 3.5: None, 5.9: None}
    while t < 5.9 - 1e-12:
        k1 = qdot(t, q)
        k2 = qdot(t + h / 2, q + h / 2 * k1)
        k3 = qdot(t + h / 2, q + h / 2 * k2)
        k4 = qdot(t + h, q + h * k3)
        q, t = q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), round(t + h, 9)
        if t in checks:
            checks[t] = q - v_d * t
    for t, e in checks.items():
        expected = e0 * np.exp(-schedule.first_order_integral(t))
        # RK4's error, relative to the start (the error itself falls to 1e-11).
        np.testing.assert_allclose(e, expected, rtol=1e-6, atol=1e-9 * 0.1)
    # By 5.9 s the error is down by exp(-k int m), over 1e7.
    assert np.all(np.abs(checks[5.9]) < 1e-7 * np.abs(e0))


# ---- the PTSf on the velocity-commanded arm -----------------------------------


@SLOW
def test_ptsf_is_safe_at_every_tick(ptsf):
    """h >= 0 for the sphere and the table rows at every tick (the filter's
    h at the measured state), and the tool's exact distances >= 0."""
    log, summary = ptsf
    assert log.barrier_names == ["sphere0", "plane0"]
    scale = np.abs(log.h).max(axis=0)
    assert np.all(log.h >= -1e-9 * scale), log.h.min(axis=0)
    assert sphere_distances(log).min() > 0.0
    assert plane_gaps(log).min() >= -1e-6
    assert summary["qp_failures"] == 0
    # The filter acted: without it the tool goes 115 mm into the sphere.
    assert summary["min_sphere_distance_m"] < 10e-3


@SLOW
def test_ptsf_reaches_the_table_at_T(ptsf):
    """The gap at T is at most 2 mm (as the torque PTSf's), and the tool ends
    at the goal."""
    _, summary = ptsf
    assert 0.0 <= summary["final_table_gap_m"] <= TABLE_AT_T_M
    assert summary["final_tool_error_m"] < 3e-3
    assert max(abs(e) for e in summary["final_joint_error_deg"]) < 0.1


@SLOW
def test_the_servo_follows_the_command(ptsf):
    """The arm follows the integrated command through its PD servo: it lags
    q_cmd by under 0.6 deg on every joint, its velocity the command's to
    within a_max / omega (the lag of a critically damped servo of bandwidth
    omega behind a command accelerating at a_max), and the command respects
    the plant's velocity limits and the filter's acceleration bound."""
    log, summary = ptsf
    assert max(summary["max_servo_error_deg"]) < 0.6
    assert np.all(np.abs(log.v_safe[:, :4]) <= 1.5 + 1e-9)
    acceleration = np.diff(log.v_safe, axis=0) / log.scenario.control_period_s
    assert np.abs(acceleration).max() <= ACCELERATION_LIMIT_RAD_S2 * (1 + 1e-9)
    lag = ACCELERATION_LIMIT_RAD_S2 / SERVO_BANDWIDTH_RAD_S
    assert np.abs(log.v[1:] - log.v_safe[:-1]).max() < lag


@SLOW
def test_summary_has_the_torque_runs_keys(ptsf):
    """summary.json of a velocity run: the torque run's keys, in order, with
    ``"command": "velocity"`` after ``filter`` and the servo's figures."""
    _, summary = ptsf
    keys = list(summary)
    assert keys[:2] == ["filter", "command"] and summary["command"] == "velocity"
    assert keys[-1] == "scenario"
    for key in ("max_servo_error_deg", "max_abs_velocity_rad_s", "max_margin"):
        assert len(np.atleast_1d(summary[key])) in (1, 7)
    json.dumps(summary, allow_nan=False)


# ---- the PTSf against the ESf (docs/reproduction.md, velocity-commanded) --------


@SLOW
def test_low_gain_esf_stops_short_of_the_table(ptsf, esf_low):
    """As in the paper: the low-gain ESf (rho = 1.5) holds the object above
    the table at T (here 7 mm; torque-commanded 9 mm), the PTSf puts it
    down; both are safe."""
    log, summary = esf_low
    assert summary["final_table_gap_m"] > 5e-3
    assert ptsf[1]["final_table_gap_m"] <= TABLE_AT_T_M
    assert np.all(log.h >= 0.0)
    assert summary["min_sphere_distance_m"] > 0.0


@SLOW
def test_activation_order_is_the_papers(ptsf, esf_low):
    """The low-gain ESf acts first, then the PTSf, and the high-gain ESf
    (rho = 4) last, later than the PTSf by over 0.1 s (paper: about 1, 1 and
    2 s; torque-commanded 1.31, 1.48, 1.95 s)."""
    high = simulate_velocity(Scenario(filter="esf", rho=4.0, sim_duration_s=2.5))
    t_high = summarize_velocity(high)["activation_time_s"]
    t_ptsf = ptsf[1]["activation_time_s"]
    t_low = esf_low[1]["activation_time_s"]
    assert t_low is not None and t_ptsf is not None and t_high is not None
    assert t_low < t_ptsf < t_high
    assert t_high - t_ptsf > 0.1
    # Before its activation the high-gain ESf's command is the nominal's.
    early = high.t < t_high
    assert np.all(delta_v_norm(high)[early] <= ACTIVATION_THRESHOLD_RAD_S)


# ---- the command line ------------------------------------------------------------


def test_cli_velocity_run_writes_the_torque_layout(tmp_path):
    """``--command velocity`` writes summary.json and log.npz as the torque
    run does (its keys and arrays, and the velocity ones), ``--command``
    defaults to torque, and torque-only options are refused."""
    assert _parser().parse_args([]).command == "torque"
    short = ["--sim-duration", "0.1", "--quiet", "--filter", "esf", "--rho", "4"]
    assert main([*short, "--output-dir", str(tmp_path / "t")]) == 0
    assert (
        main([*short, "--command", "velocity", "--output-dir", str(tmp_path / "v")])
        == 0
    )
    torque = json.loads((tmp_path / "t" / "summary.json").read_text())
    velocity = json.loads((tmp_path / "v" / "summary.json").read_text())
    assert "command" not in torque and velocity["command"] == "velocity"
    assert [k for k in velocity if k in torque] == list(torque)
    arrays_t, arrays_v = (
        np.load(tmp_path / "t" / "log.npz"),
        np.load(tmp_path / "v" / "log.npz"),
    )
    assert set(arrays_t.files) < set(arrays_v.files)
    for name in ("v_nominal", "v_safe", "q_command", "margin"):
        assert arrays_v[name].shape[0] == 101
    with pytest.raises(SystemExit) as exc:
        main([*short, "--command", "velocity", "--robust"])
    assert exc.value.code == 2


@SLOW
def test_compare_velocity_has_the_torque_figures_and_table(tmp_path, monkeypatch):
    """``--compare --command velocity``: Figs. 3-9 under the torque
    comparison's names (Fig. 5 is the velocity the filter changes; it and
    Fig. 9 are rendered, the others only drawn), the same table columns, and
    the jerk the filter adds against the nominal run."""
    base = Scenario(sim_duration_s=2.0)  # past the PTSf's activation (1.9 s)
    runs = compare.run_methods(
        base, [compare.PTSF, compare.NOMINAL], quiet=True, command="velocity"
    )
    save = plots.save_figure

    def save_some(fig, directory, name, formats=("png",), **kw):
        if name.startswith(("fig5", "fig9")):
            return save(fig, directory, name, formats, **kw)
        return [directory / f"{name}.png"]

    monkeypatch.setattr(plots, "save_figure", save_some)
    names = {p.stem for p in compare.write_figures(runs, tmp_path, ("png",))}
    assert (tmp_path / "fig5_filter_velocity.png").stat().st_size > 0
    assert names == {
        "fig3_tool_path",
        "fig4_distance",
        "fig5_filter_velocity",
        "fig6_joints",
        "fig7_errors",
        "fig8_torques",
        "fig8_torque_detail",
        "fig9_jerk",
    }
    rows = compare.comparison_rows(runs)
    assert [list(r) for r in rows] == [
        ["method", *(c[0] for c in compare._columns())]
    ] * 2
    ptsf_row = rows[0]
    assert ptsf_row["activation_time_s"] is not None
    assert ptsf_row["peak_early_filter_jerk_rad_s3"] > 0
    assert runs["ptsf"].summary["command"] == "velocity"
