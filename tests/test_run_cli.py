"""The command line: the paper's run end to end, its outputs, its errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ptsf_drake.baxter.diagram import make_filter_schedule, make_nominal_schedule
from ptsf_drake.run import _parser, scenario_from_args

MAIN = [sys.executable, "-m", "ptsf_drake.run"]


def _run(args, cwd):
    return subprocess.run(MAIN + args, cwd=cwd, capture_output=True, text=True)


@pytest.fixture(scope="module")
def ptsf_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "ptsf"
    result = _run(["--filter", "ptsf", "--output-dir", str(out), "--quiet"], out.parent)
    assert result.returncode == 0, result.stderr
    return out, result


@pytest.mark.slow  # the paper's 6-s run in a subprocess (10-24 s)
def test_paper_run_meets_the_reproduction_figures(ptsf_run):
    out, result = ptsf_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["filter"] == "ptsf"
    assert summary["min_sphere_distance_m"] > -0.5e-3
    assert summary["min_table_gap_m"] > -0.5e-3
    assert abs(summary["final_table_gap_m"]) < 2e-3
    assert summary["final_tool_error_m"] < 3e-3
    assert len(summary["final_joint_error_deg"]) == 7
    assert len(summary["max_abs_torque_nm"]) == 7
    assert 0.5 < summary["activation_time_s"] < 2.0
    assert summary["qp_failures"] == 0
    assert summary["wall_time_s"] > 0 and summary["filter_tick_median_us"] > 0
    scenario = summary["scenario"]
    assert scenario["duration_s"] == 6.0 and scenario["c"] == 1.2
    assert scenario["spheres"][0]["radius_m"] == 0.15
    assert "table gap at T" in result.stdout


@pytest.mark.slow  # the paper's 6-s run in a subprocess
def test_log_arrays(ptsf_run):
    out, _ = ptsf_run
    log = np.load(out / "log.npz")
    n = log["t"].size
    assert n == 6001
    np.testing.assert_allclose(np.diff(log["t"]), 1e-3)
    for name, width in [
        ("q", 7),
        ("v", 7),
        ("q_desired", 7),
        ("v_desired", 7),
        ("tau_nominal", 7),
        ("tau_safe", 7),
        ("h", 2),
        ("p_tool", 3),
    ]:
        assert log[name].shape == (n, width), name
        assert np.all(np.isfinite(log[name]))
    # The summary is computed from these arrays: the table gap at T.
    summary = json.loads((out / "summary.json").read_text())
    assert log["h"][-1, 1] == pytest.approx(summary["final_table_gap_m"], abs=1e-9)


@pytest.mark.slow  # two 6-s runs in subprocesses (20 s)
def test_sphere_dz_and_esf_options(tmp_path):
    out = tmp_path / "esf"
    result = _run(
        [
            "--filter",
            "esf",
            "--rho",
            "1.5",
            "--sphere-dz",
            "-0.01",
            "--output-dir",
            str(out),
            "--quiet",
        ],
        tmp_path,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["rho"] == 1.5
    assert summary["scenario"]["spheres"][0]["center_m"][2] == pytest.approx(0.22)
    assert summary["final_table_gap_m"] > 5e-3  # the low-gain ESf stays above


@pytest.mark.slow  # a subprocess each (6-11 s)
@pytest.mark.parametrize(
    "args, needle",
    [
        (["--filter", "magic"], "invalid choice"),
        (["--rho", "-1", "--filter", "esf"], "rho=-1.0 must be > 0"),
        (["--c", "nan"], "not finite"),
        (["--mu2-max", "0.5"], "mu2_max=0.5"),
        (["--mu2-blend", "20"], "mu2_blend=20.0 must be in [0, 2 (mu2_max - 1)]"),
        (["--scenario", "does/not/exist.yaml"], "does not exist"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, needle):
    result = _run([*args, "--output-dir", str(tmp_path / "o"), "--quiet"], tmp_path)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert needle in lines[-1]
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # a subprocess (7 s)
def test_malformed_scenario_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("filter: ptsf\nno_such_key: 3\n")
    result = _run(["--scenario", str(bad), "--quiet"], tmp_path)
    assert result.returncode == 2
    assert "no_such_key" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.slow  # the paper's 6-s run in a subprocess, twice
def test_refuses_to_overwrite_an_earlier_run(ptsf_run):
    out, _ = ptsf_run
    before = (out / "summary.json").read_text()
    result = _run(["--output-dir", str(out), "--quiet"], out.parent)
    assert result.returncode == 2 and "--overwrite" in result.stderr
    assert (out / "summary.json").read_text() == before


def test_mu2_blend_0_is_the_papers_hard_clip_at_0_6_T():
    """``--mu2-blend 0``: k0 of the PTSf and of the nominal jumps at 3.6 s by
    c (2/T) mu2 mu1 = c 6.25 (2/6) 2.5; with the default it is continuous and
    mu2 saturates at 3.81 s."""
    clip = scenario_from_args(_parser().parse_args(["--mu2-blend", "0"]))
    default = scenario_from_args(_parser().parse_args([]))
    assert (clip.mu2_blend, default.mu2_blend) == (0.0, 2.5)
    for make, c in ((make_filter_schedule, clip.c), (make_nominal_schedule, 1.0)):
        jump = make(clip).gains(3.6 - 1e-9)[1] - make(clip).gains(3.6 + 1e-9)[1]
        assert jump == pytest.approx(c * (2 / 6) * 6.25 * 2.5, rel=1e-6)
        smooth = make(default)
        assert smooth.gains(3.6 - 1e-9)[1] == pytest.approx(
            smooth.gains(3.6 + 1e-9)[1], abs=1e-6
        )
        assert smooth.t_saturation == pytest.approx(6 * (1 - 1 / 7.5**0.5))
        assert smooth.t_saturation == pytest.approx(3.809, abs=1e-3)


def test_sigma_min_is_reported_only_with_a_filter():
    """Assumption 1's sigma_min(J) is the filter's: a run without one prints
    n/a, not the zeros its log holds."""
    from ptsf_drake.baxter import outputs
    from ptsf_drake.baxter.scenario import Scenario

    lines = {}
    for name in ("ptsf", "none"):
        sc = Scenario(filter=name, sim_duration_s=0.05)
        text = outputs.format_summary(outputs.run_one(sc, quiet=True)[1])
        (line,) = [x for x in text.splitlines() if "sigma_min" in x]
        lines[name] = line.split()[-1]
    assert lines["none"] == "n/a"
    assert float(lines["ptsf"]) > 0.1  # the tool's Jacobian is far from singular
