"""Robustness studies: velocity measurement noise, model mismatch (payload,
joint damping) and torque saturation at 50/15 N m.

Tolerances (docs/reliability.md has the measured values):

- velocity noise, std 0.02 rad/s: no penetration beyond 0.5 mm, tool error
  at T <= 3 mm;
- an unknown payload of 0.1 kg: the table is penetrated by at most 6 mm, and
  the penetration grows linearly with the payload (a constant disturbance
  against the row's stiffness k0);
- the controller's damping 10 % low: penetration at most 3 mm;
- torque saturation: no effect when the limits are not reached; with a known
  1.5 kg payload the limits bind and the run stays safe (0.5 mm).
"""

import json

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from ptsf_drake.baxter.diagram import MakeStudyDiagram
from ptsf_drake.baxter.metrics import obstacle_distance, plane_gaps, summarize
from ptsf_drake.baxter.model import EFFORT_LIMITS_NM
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.noise import VelocityNoise
from ptsf_drake.run import _parser, main, scenario_from_args

TOLERANCE_M = 5e-4


def _margin(log) -> float:
    return float(obstacle_distance(log).min())


@pytest.fixture(scope="module")
def baseline():
    return simulate(Scenario())


# ---- velocity noise -------------------------------------------------------


def test_velocity_noise_block_is_seeded_white_and_held_per_tick():
    period, std = 1e-3, 0.02
    dut = VelocityNoise(
        num_positions=7, num_velocities=7, std_rad_s=std, period_s=period, seed=5
    )
    context = dut.CreateDefaultContext()
    x = np.arange(14.0)
    dut.get_state_input_port().FixValue(context, x)

    def measured(t):
        context.SetTime(t)
        return dut.get_measured_state_output_port().Eval(context).copy()

    samples = np.array([measured(k * period) - x for k in range(4000)])
    assert not np.any(samples[:, :7])  # positions are not touched
    w = samples[:, 7:]
    assert w.std() == pytest.approx(std, rel=0.03)
    assert abs(w.mean()) < 4 * std / np.sqrt(w.size)
    lag1 = np.mean(w[1:] * w[:-1]) / w.var()
    assert abs(lag1) < 0.03  # independent from tick to tick
    # Held within a tick, reproducible, and the seed matters.
    np.testing.assert_array_equal(measured(0.0121), measured(0.0121 + 0.8 * period))
    np.testing.assert_allclose(measured(0.0121)[7:] - x[7:], dut.Sample(12), atol=1e-14)
    other = VelocityNoise(
        num_positions=7, num_velocities=7, std_rad_s=std, period_s=period, seed=6
    )
    assert not np.allclose(other.Sample(12), dut.Sample(12))


@pytest.mark.slow  # two noisy runs (3 s)
def test_noisy_run_is_reproducible():
    short = Scenario(velocity_noise_std_rad_s=0.02, noise_seed=3, sim_duration_s=1.0)
    a, b = simulate(short), simulate(short)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.tau_safe, b.tau_safe)
    c = simulate(short.replace(noise_seed=4))
    assert not np.allclose(a.tau_safe, c.tau_safe)


@pytest.fixture(scope="module", params=[0, 1])
def noisy(request):
    return simulate(Scenario(velocity_noise_std_rad_s=0.02, noise_seed=request.param))


@pytest.mark.slow  # noisy 6-s runs (10-12 s)
def test_safe_under_velocity_noise(noisy, baseline):
    # The noise reaches the controller and the filter (the torques differ).
    assert np.abs(noisy.tau_safe - baseline.tau_safe).max() > 0.1
    assert _margin(noisy) >= -TOLERANCE_M
    assert noisy.qp_failures == 0
    assert np.all(np.isfinite(noisy.tau_safe))
    summary = summarize(noisy)
    assert summary["final_tool_error_m"] <= 3e-3
    assert summary["safety_margin_m"] == pytest.approx(_margin(noisy))


# ---- model mismatch -------------------------------------------------------


@pytest.fixture(scope="module")
def unknown_payload():
    return {m: simulate(Scenario(payload_kg=m)) for m in (0.05, 0.1)}


@pytest.mark.slow  # three 6-s payload runs (12 s)
def test_unknown_payload_penetration_is_bounded_and_linear(unknown_payload):
    """The controller's model lacks the payload: the arm sags and the table row
    (stiffness k0 = c^2 mu2_max^2 at the end) yields in proportion."""
    gap_T = {m: plane_gaps(log)[-1, 0] for m, log in unknown_payload.items()}
    pen = {m: -_margin(log) for m, log in unknown_payload.items()}
    assert 0 < pen[0.1] <= 6e-3
    assert gap_T[0.1] < 0  # the sag ends below the table...
    assert 0.4 <= pen[0.05] / pen[0.1] <= 0.6  # ...linearly in the payload
    for log in unknown_payload.values():
        assert log.qp_failures == 0 and np.all(np.isfinite(log.tau_safe))


@pytest.mark.slow  # two 6-s runs (9 s)
def test_known_payload_is_exact_again():
    """With the payload in the controller's model the guarantee is back."""
    log = simulate(Scenario(payload_kg=0.1, controller_payload_kg=0.1))
    assert _margin(log) >= -TOLERANCE_M


@pytest.mark.slow  # a 6-s run (5 s)
def test_underestimated_damping_penetration_is_bounded():
    log = simulate(Scenario(controller_damping_scale=0.9))
    assert -3e-3 <= _margin(log) < 0  # a guarantee lost, by millimetres
    assert log.qp_failures == 0


# ---- torque saturation ----------------------------------------------------


def test_saturation_clamps_the_applied_torque_at_the_limits():
    commanded = np.array([100.0, -100.0, 100.0, -100.0, 30.0, -30.0, 30.0])
    for saturate, expected in (
        (True, np.sign(commanded) * EFFORT_LIMITS_NM),
        (False, commanded),
    ):
        study = MakeStudyDiagram(Scenario(torque_saturation=saturate))
        simulator = Simulator(study.diagram)
        simulator.Initialize()
        context = simulator.get_mutable_context()
        study.safety_filter.GetMyMutableContextFromRoot(context).SetDiscreteState(
            0, commanded
        )
        simulator.AdvanceTo(1e-3)
        applied = study.plant.get_net_actuation_output_port().Eval(
            study.plant.GetMyContextFromRoot(context)
        )
        np.testing.assert_allclose(applied, expected)


@pytest.mark.slow  # a 6-s run (5 s)
def test_saturation_does_nothing_below_the_limits(baseline):
    assert np.all(np.abs(baseline.tau_safe) < EFFORT_LIMITS_NM)
    log = simulate(Scenario(torque_saturation=True))
    np.testing.assert_array_equal(log.q, baseline.q)


@pytest.mark.slow  # a 6-s saturated run (12 s)
def test_saturation_binding_with_a_heavy_payload_stays_safe():
    heavy = Scenario(payload_kg=1.5, controller_payload_kg=1.5)
    free = simulate(heavy)
    clamped = simulate(heavy.replace(torque_saturation=True))
    assert np.any(np.abs(free.tau_safe) > EFFORT_LIMITS_NM)  # limits are needed
    assert np.any(np.abs(clamped.tau_safe) > EFFORT_LIMITS_NM)  # and they bind
    assert not np.allclose(clamped.q, free.q)
    assert _margin(free) >= -TOLERANCE_M
    assert _margin(clamped) >= -TOLERANCE_M
    assert clamped.qp_failures == 0


# ---- the command line -----------------------------------------------------


def test_cli_robustness_options_set_the_scenario():
    args = _parser().parse_args(
        [
            "--velocity-noise",
            "0.03",
            "--noise-seed",
            "7",
            "--payload-kg",
            "0.2",
            "--controller-payload-kg",
            "0.1",
            "--controller-damping-scale",
            "0.9",
            "--torque-saturation",
            "--sim-duration",
            "6.5",
        ]
    )
    s = scenario_from_args(args)
    assert (s.velocity_noise_std_rad_s, s.noise_seed) == (0.03, 7)
    assert (s.payload_kg, s.controller_payload_kg) == (0.2, 0.1)
    assert s.controller_damping_scale == 0.9 and s.torque_saturation
    assert s.sim_duration_s == 6.5
    assert scenario_from_args(_parser().parse_args([])) == Scenario()


@pytest.mark.slow  # a 6-s run through the CLI (5 s)
def test_cli_noisy_run_reports_the_margin(tmp_path):
    out = tmp_path / "noisy"
    argv = "--velocity-noise 0.02 --noise-seed 1 --sim-duration 2 --quiet"
    assert main([*argv.split(), "--output-dir", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["velocity_noise_std_rad_s"] == 0.02
    assert summary["scenario"]["noise_seed"] == 1
    assert summary["safety_margin_m"] == pytest.approx(
        min(summary["min_sphere_distance_m"], summary["min_table_gap_m"])
    )
