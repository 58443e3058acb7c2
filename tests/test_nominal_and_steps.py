"""The nominal controller alone, and the simulation's step-size convergence."""

import numpy as np
import pytest

from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate


def test_nominal_controller_converges_by_T_from_an_initial_error():
    offset = np.radians([3.0, -3.0, 2.0, -2.0, 3.0, -3.0, 2.0])
    log = simulate(Scenario(filter="none", initial_offset_rad=offset.tolist()))
    k_T = log.t.size - 1
    error_deg = np.degrees(np.abs(log.q - log.q_desired))
    assert error_deg[0].max() == pytest.approx(3.0)
    assert error_deg[k_T].max() < 0.1
    # Prescribed-time, not asymptotic: the error is already small well before T.
    # (Joint 7 lags: its inertia over its damping is 0.7 ms, under the 1 ms
    # step, so the discrete plant's implicit damping realizes only part of the
    # commanded acceleration; see diagram.py.)
    assert error_deg[int(4.5 / 1e-3), :6].max() < 0.05
    assert error_deg[int(4.5 / 1e-3), 6] < 0.5
    assert not (log.delta_tau_norm > 0).any()  # no filter in the loop


@pytest.mark.slow  # two 6-s runs at 0.5 ms (16-17 s)
@pytest.mark.parametrize("filter_name, rho", [("ptsf", 4.0), ("esf", 1.5)])
def test_halving_the_step_changes_the_figures_less_than_their_tolerance(
    filter_name, rho
):
    """Evidence for the discrete 1 ms plant: at 0.5 ms the reported figures move
    by far less than their tolerances (0.5 mm for safety, 2-3 mm at T)."""
    base = summarize(simulate(Scenario(filter=filter_name, rho=rho)))
    fine = summarize(
        simulate(
            Scenario(
                filter=filter_name, rho=rho, time_step_s=5e-4, control_period_s=5e-4
            )
        )
    )
    for key, tolerance in [
        ("min_sphere_distance_m", 0.5e-3),
        ("min_table_gap_m", 0.5e-3),
        ("final_table_gap_m", 2e-3),
        ("final_tool_error_m", 3e-3),
    ]:
        assert abs(base[key] - fine[key]) < 0.1 * tolerance, key
    assert abs(base["activation_time_s"] - fine["activation_time_s"]) < 2e-3
    joint = np.abs(
        np.subtract(base["final_joint_error_deg"], fine["final_joint_error_deg"])
    )
    assert joint.max() < 0.05
