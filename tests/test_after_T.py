"""At and after the prescribed time T: finite gains, a valid exponential row
after the clip, and a closed loop that runs 1 s past T safely."""

import json
import math

import numpy as np
import pytest

from ptsf_drake.baxter.metrics import index_at, obstacle_distance, plane_gaps
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.run import main
from ptsf_drake.schedules import PrescribedTimeSchedule

T = 6.0


@pytest.mark.parametrize("blend", [0.0, 2.5])
@pytest.mark.parametrize("mu2_max", [1.0, 6.25, 1e8])
def test_gains_at_and_after_T_are_the_clipped_exponential_row(mu2_max, blend):
    """Past the clip, k1 = 2 c m and k0 = c^2 m^2 with m = mu2_max: the row is
    the exponential CBF (s + c mu2_max)^2 (errata, reading 3), for every t."""
    blend = min(blend, 2 * (mu2_max - 1))
    c = 1.2
    schedule = PrescribedTimeSchedule(T=T, c=c, mu2_max=mu2_max, blend=blend)
    assert schedule.t_saturation < T
    m = c * mu2_max
    for t in (schedule.t_saturation, T - 1e-12, T, T + 1.0, 1e9):
        k1, k0 = schedule.gains(t)
        assert (k1, k0) == pytest.approx((2 * m, m * m), rel=1e-12)
        assert schedule.rate(t) == pytest.approx(m)
    # Just before the clip the gains are finite and below their clipped values.
    for t in np.linspace(0.0, schedule.t_saturation, 50, endpoint=False):
        k1, k0 = schedule.gains(t)
        assert math.isfinite(k1) and math.isfinite(k0)
        assert k1 <= 2 * m * (1 + 1e-12)


def test_reference_rests_at_the_goal_after_T():
    s = Scenario()
    ref = ParabolicReference(
        q_start=s.q_start, q_apex=s.q_apex, q_goal=s.q_goal, duration_s=T
    )
    for t in (T, T + 0.5, T + 100.0):
        q, v, vdot, jerk = ref.Evaluate(t)
        np.testing.assert_allclose(q, s.q_goal, atol=1e-12)
        assert not np.any(v) and not np.any(vdot) and not np.any(jerk)


@pytest.fixture(scope="module")
def past_T():
    """The paper's PTSf run, simulated until T + 1 s."""
    return simulate(Scenario(sim_duration_s=T + 1.0))


def test_run_past_T_is_finite_and_safe(past_T):
    log = past_T
    assert log.t[-1] == pytest.approx(T + 1.0)
    for name, x in log.arrays().items():
        assert np.all(np.isfinite(x)), name
    assert obstacle_distance(log).min() >= -5e-4
    assert log.qp_failures == 0
    after = log.t >= T
    assert np.all(log.h[after] > -1e-6)  # every barrier (h in m^2 or m)


def test_after_T_the_tool_rests_on_the_table_at_the_goal(past_T):
    """The goal C is on the table: after T the tool stays within 2 mm of it,
    above the table by at most 2 mm, and the arm comes to rest."""
    log = past_T
    after = log.t >= T
    error = np.linalg.norm(log.p_tool[after] - log.p_tool_desired[after], axis=1)
    assert error.max() < 2e-3
    gap = plane_gaps(log)[after, 0]
    assert gap.min() >= -5e-4 and gap.max() < 2e-3
    last = log.t >= T + 0.5
    assert np.abs(log.v[last]).max() < 1e-2
    # The filter's gains are the clipped ones: its torque stays bounded.
    k_T = index_at(log, T)
    assert np.abs(log.tau_safe[after]).max() <= 1.5 * np.abs(log.tau_safe[:k_T]).max()


@pytest.mark.slow  # a 6-s run past T through the CLI (5 s)
def test_cli_runs_past_T(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(
            [
                "--filter",
                "esf",
                "--sim-duration",
                "7",
                "--quiet",
                "--output-dir",
                str(out),
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["sim_duration_s"] == 7.0
    assert summary["time_at_T_s"] == pytest.approx(T)  # figures taken at T
    assert summary["safety_margin_m"] >= -5e-4
    assert summary["qp_failures"] == 0
    with np.load(out / "log.npz") as data:
        assert data["t"][-1] == pytest.approx(7.0)
        assert np.all(np.isfinite(data["tau_safe"]))
