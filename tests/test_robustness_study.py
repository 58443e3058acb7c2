"""The robustness study (``python -m ptsf_drake.tools.robustness``), small.

Its plan runs each scenario once and fills every place of every table; a
small variant through the sweep machinery gives rows equal to simulating the
same scenarios directly, and writes tables whose verdicts follow from those
rows.
"""

import dataclasses
import json

import pytest

from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.robustness import TARGET_CASES, closest_approach_m
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.tools import robustness
from ptsf_drake.tools.sweep import SerialExecutor, apply_variant


def _scenario(changes):
    return dataclasses.replace(Scenario(), **changes)


def test_the_full_plan_runs_each_scenario_once_and_fills_every_place():
    plan = robustness.plan_study()
    scenarios = [_scenario(case.changes) for case in plan.cases]
    assert all(a != b for i, a in enumerate(scenarios) for b in scenarios[i + 1 :])
    labels = [label for case in plan.cases for label in case.labels]
    mismatch = {(g, m, r, a, v) for g, _, m, r, a, v in labels if g == "mismatch"}
    expected = {
        ("mismatch", method, robust, axis, value)
        for method in robustness.METHODS
        for robust in (False, True)
        for axis, values in robustness.AXES.items()
        for value in values
    }
    assert mismatch == expected
    targets = {name for g, name, *_ in labels if g == "target"}
    assert targets == set(TARGET_CASES)
    # The exact model is every axis's zero (one run each way per filter).
    robust_ptsf = _scenario({"robust": True})
    exact = [c for c in plan.cases if _scenario(c.changes) == robust_ptsf]
    assert len(exact) == 1 and len(exact[0].labels) >= 5
    assert len(plan.cases) < 150  # under 10 minutes on 2 cores


@pytest.mark.slow  # a small study and its direct runs (13 s)
def test_a_small_study_gives_the_rows_of_direct_runs(tmp_path):
    base = Scenario(sim_duration_s=0.6)
    plan = robustness.plan_study(
        axes={"payload_kg": (0.3,)},
        methods=("ptsf",),
        targets=False,
        torque_limit_payloads_kg=(),
        experiment=False,
    )
    assert len(plan.cases) == 4  # payload 0.3 and exact, paper and robust
    rows = robustness.run_study(
        plan, base=base, executor=SerialExecutor(), progress=False
    )
    assert all(r["status"] == "ok" for r in rows)
    for robust in (False, True):
        row = next(
            r
            for r in rows
            if r["group"] == "mismatch" and r["robust"] == robust and r["value"] == 0.3
        )
        direct = summarize(simulate(base.replace(payload_kg=0.3, robust=robust)))
        for key in ("min_sphere_distance_m", "min_table_gap_m", "final_tool_error_m"):
            assert row[key] == direct[key], key
        assert row["closest_approach_m"] == closest_approach_m(direct)
        for j in range(7):
            assert row[f"torque_fuzziness_nm_{j}"] == direct["torque_fuzziness_nm"][j]
    robustness.write_study(tmp_path, rows, {"wall_time_s": 1.0})
    for name in ("results.csv", "mismatch.png", "robustness.md", "study.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    text = (tmp_path / "robustness.md").read_text()
    assert "## unknown payload (kg)" in text
    study = json.loads((tmp_path / "study.json").read_text())
    cost = study["verdicts"]["cost"]["ptsf"]
    paper = next(r for r in rows if r["group"] == "cost" and not r["robust"])
    robust_row = next(r for r in rows if r["group"] == "cost" and r["robust"])
    assert cost["gap_difference_m"] == pytest.approx(
        robust_row["final_table_gap_m"] - paper["final_table_gap_m"]
    )
    # Neither filter acts in the first 0.6 s.
    assert cost["activation_difference_s"] is None
    assert cost["activation within target"]


def test_integer_fields_stay_integers_in_a_variant():
    scenario = apply_variant(Scenario(), {"noise_seed": 2, "payload_kg": 1})
    assert scenario.noise_seed == 2 and isinstance(scenario.noise_seed, int)
    assert isinstance(scenario.payload_kg, float)
    with pytest.raises(ConfigurationError, match=r"noise_seed=2\.5 must be an integer"):
        apply_variant(Scenario(), {"noise_seed": 2.5})


def test_the_study_refuses_an_output_directory_that_holds_files(tmp_path, capsys):
    (tmp_path / "old.txt").write_text("x")
    with pytest.raises(SystemExit) as exit_info:
        robustness.main(["--output-dir", str(tmp_path), "--quiet"])
    assert exit_info.value.code == 2
    assert "already holds files" in capsys.readouterr().err
