"""The paper's claims (Section V) on the default scenario, as tests.

One test per item of "What a faithful reproduction shows" (items 1-10), with
the tolerances proposed there or tighter; where the paper only says
"about", the tolerance is a named constant below. The four 6-s runs (PTSf,
ESf rho = 4, ESf rho = 1.5 and the nominal controller alone) are shared by
a module-scoped fixture; the height study adds two runs.
"""

import numpy as np
import pytest

from ptsf_drake.baxter.compare import ALL_METHODS, run_methods
from ptsf_drake.baxter.height_study import classify, lowered
from ptsf_drake.baxter.metrics import (
    filter_active,
    joint_jerk,
    reference_jerk,
)
from ptsf_drake.baxter.model import EFFORT_LIMITS_NM
from ptsf_drake.baxter.outputs import run_one
from ptsf_drake.baxter.scenario import Scenario

pytestmark = pytest.mark.slow

FILTERED = ("ptsf", "esf_high", "esf_low")
SAFETY_MARGIN_M = 5e-4  # item 1: no penetration beyond 0.5 mm
ABOUT_1_S = (0.5, 1.6)  # item 5: "at about 1 s" (activation window, s)
ABOUT_2_S = (1.6, 2.5)  # item 5: "at about 2 s"
MIN_ACTIVATION_LAG_S = 0.4  # item 5: high-gain ESf at least this after PTSf
SEVERAL_TIMES = 3.0  # item 6: "several times" (paper: an order of magnitude)
CLOSE_FACTOR = 2.0  # item 6: "close": within this factor
ABOUT_4_S = (3.5, 4.5)  # item 7: the filters drop "after about 4 s"


@pytest.fixture(scope="module")
def runs():
    return run_methods(Scenario(), ALL_METHODS, quiet=True)


def _s(runs, key):
    return runs[key].summary


# ---- 1. safety ---------------------------------------------------------------


@pytest.mark.parametrize("key", FILTERED)
def test_1_every_filter_is_safe_and_the_qp_always_solves(runs, key):
    s, log = _s(runs, key), runs[key].log
    assert s["min_sphere_distance_m"] >= -SAFETY_MARGIN_M
    assert s["min_table_gap_m"] >= -SAFETY_MARGIN_M
    assert s["qp_failures"] == 0
    assert np.all(log.qp_status == 0)
    assert np.all(log.h > -SAFETY_MARGIN_M)  # the filter's own h_i, every tick


def test_1_the_sphere_is_in_the_way_of_the_nominal_controller(runs):
    # Without this, item 1 would hold trivially.
    assert _s(runs, "nominal")["min_sphere_distance_m"] < -0.05


# ---- 2-4. reaching the table -------------------------------------------------


def test_2_ptsf_puts_the_object_on_the_table_at_T(runs):
    s = _s(runs, "ptsf")
    assert -SAFETY_MARGIN_M <= s["final_table_gap_m"] <= 2e-3
    assert s["final_tool_error_m"] <= 3e-3
    assert np.max(np.abs(s["final_joint_error_deg"])) <= 0.2


def test_3_high_gain_esf_also_reaches_the_table(runs):
    assert -SAFETY_MARGIN_M <= _s(runs, "esf_high")["final_table_gap_m"] <= 3e-3


def test_4_low_gain_esf_stays_about_a_centimetre_above_the_table(runs):
    s = _s(runs, "esf_low")
    assert 5e-3 <= s["final_table_gap_m"] <= 25e-3
    errors = np.abs(s["final_joint_error_deg"])
    assert int(np.argmax(errors)) == 1, f"joint 2 should lag most: {errors}"
    assert 0.5 <= errors[1] <= 2.0


# ---- 5. activation -----------------------------------------------------------


def test_5_activation_times(runs):
    t = {k: _s(runs, k)["activation_time_s"] for k in FILTERED}
    assert None not in t.values(), t
    assert ABOUT_1_S[0] <= t["ptsf"] <= ABOUT_1_S[1], t
    assert ABOUT_1_S[0] <= t["esf_low"] <= ABOUT_1_S[1], t
    assert ABOUT_2_S[0] <= t["esf_high"] <= ABOUT_2_S[1], t
    assert t["esf_high"] - t["ptsf"] >= MIN_ACTIVATION_LAG_S, t


# ---- 6. early jerk -----------------------------------------------------------


def test_6_high_gain_esf_has_several_times_the_early_jerk_of_the_ptsf(runs):
    # The jerk the filter adds (beyond the paired nominal run), t < T/2.
    j = {k: _s(runs, k)["peak_early_filter_jerk_rad_s3"] for k in FILTERED}
    assert j["esf_high"] >= SEVERAL_TIMES * j["ptsf"], j
    assert j["ptsf"] / CLOSE_FACTOR <= j["esf_low"] <= CLOSE_FACTOR * j["ptsf"], j


def test_6_the_total_early_jerk_is_ordered_the_same_way(runs):
    # Total joint jerk (Fig. 9) includes the reference's and the wrist's own
    # jerk, common to every method; the ordering must still hold.
    j = {k: _s(runs, k)["peak_early_jerk_rad_s3"] for k in FILTERED}
    assert j["esf_high"] > 2.0 * j["ptsf"], j
    assert j["esf_low"] <= CLOSE_FACTOR * j["ptsf"], j


def test_6_the_high_gain_esf_jerk_peaks_at_its_late_onset(runs):
    # The paper's explanation: reacting later, it must ramp up faster.
    run = runs["esf_high"]
    t, jerk = run.jerk_t, run.jerk - runs["nominal"].jerk
    early = filter_active(run.log)[1:] & (t < 0.5 * run.log.scenario.duration_s)
    k = np.flatnonzero(early)[np.argmax(np.abs(jerk[early]).max(axis=1))]
    assert t[k] - _s(runs, "esf_high")["activation_time_s"] < 0.1


def test_jerk_measures_the_arm_not_noise(runs):
    # Alone, the nominal controller tracks the C3 reference, so the
    # differenced commanded acceleration must equal the reference's analytic
    # jerk. Joints 1-3 only: the wrist lags its reference by up to 2 deg on
    # this model (the discrete plant's implicit damping), which couples into
    # joints 4-7.
    log = runs["nominal"].log
    _, jerk = joint_jerk(log)
    ref = reference_jerk(log)[1:]
    error = np.abs(jerk - ref)[:, :3].max(axis=0)
    assert np.all(error <= 0.05 * np.abs(ref[:, :3]).max(axis=0)), error


# ---- 7. the filters drop after the sphere ------------------------------------


@pytest.mark.parametrize("key", FILTERED)
def test_7_filter_drops_sharply_when_the_tool_passes_under_the_sphere(runs, key):
    log = runs[key].log
    t, x = log.t, log.delta_tau_norm
    window = (t >= 2.0) & (t <= ABOUT_4_S[1])
    k_peak = np.flatnonzero(window)[np.argmax(x[window])]
    k_drop = k_peak + np.flatnonzero(x[k_peak:] < 0.05 * x[k_peak])[0]
    assert ABOUT_4_S[0] <= t[k_drop] <= ABOUT_4_S[1], t[k_drop]
    assert t[k_drop] - t[k_peak] <= 0.6  # sharply: to 5 % within 0.6 s


def test_7_only_the_low_gain_esf_acts_noticeably_in_the_last_2_s(runs):
    def share(key):
        log = runs[key].log
        T = log.scenario.duration_s
        return log.delta_tau_norm[log.t >= T - 2.0].max() / log.delta_tau_norm.max()

    assert share("esf_low") >= 0.10
    assert share("ptsf") <= 0.05
    assert share("esf_high") <= 0.05


# ---- 8. deviations -----------------------------------------------------------


def test_8_joints_1_and_3_deviate_most_and_the_low_gain_esf_most_of_all(runs):
    dev = {
        k: np.abs(runs[k].log.q - runs[k].log.q_desired).max(axis=0) for k in FILTERED
    }
    for k, d in dev.items():
        assert set(np.argsort(d)[-2:]) == {0, 2}, (k, np.degrees(d))
    for j in (0, 2):
        assert dev["esf_low"][j] > max(dev["ptsf"][j], dev["esf_high"][j])


# ---- 9. torques --------------------------------------------------------------


@pytest.mark.parametrize("key", FILTERED)
def test_9_torques_beyond_gravity_stay_within_the_limits(runs, key):
    run = runs[key]
    assert np.all(np.isfinite(run.log.tau_safe))
    beyond = np.abs(run.torque_beyond_gravity).max(axis=0)
    assert np.all(beyond <= EFFORT_LIMITS_NM), beyond


# ---- 10. obstacle height -----------------------------------------------------


@pytest.fixture(scope="module")
def lowered_runs():
    return {dz: run_one(lowered(Scenario(), dz), quiet=True) for dz in (-0.12, -0.067)}


def test_10_default_sphere_the_tool_passes_under(runs):
    assert classify(runs["ptsf"].log)["outcome"] == "under"


def test_10_sphere_lowered_120_mm_the_tool_goes_over_and_reaches_the_goal(
    lowered_runs,
):
    log, s = lowered_runs[-0.12]
    assert classify(log)["outcome"] == "over"
    assert s["min_sphere_distance_m"] >= -SAFETY_MARGIN_M
    assert s["min_table_gap_m"] >= -SAFETY_MARGIN_M
    assert s["final_tool_error_m"] <= 3e-3
    assert s["final_table_gap_m"] <= 2e-3


def test_10_sphere_lowered_67_mm_stays_safe_and_reports_its_outcome(
    lowered_runs, record_property
):
    # The paper's knife-edge case (Fig. 10 b: stuck). Only safety is
    # asserted; the outcome is reported (on this model: passes under).
    log, s = lowered_runs[-0.067]
    outcome = classify(log)
    record_property("outcome_dz_-0.067", outcome["outcome"])
    print(f"sphere lowered 67 mm: {outcome}")
    assert s["min_sphere_distance_m"] >= -SAFETY_MARGIN_M
    assert s["min_table_gap_m"] >= -SAFETY_MARGIN_M
    assert s["qp_failures"] == 0
