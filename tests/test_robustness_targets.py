"""Issue 11's targets for ``--robust``, measured from summary.json.

Every target case (``baxter.robustness.TARGET_CASES``: the exact model, an
unknown payload of 0.3 and 0.5 kg, the controller's damping at 0.8 and 1.2
times the plant's, friction with noise, and a mix of all four with the PTSf
and the ESf rho = 4) keeps the tool at least -0.5 mm from the sphere and the
table, within 2 mm of the table at T and within 3 mm of its goal at T. With
nothing wrong, ``--robust`` costs at most 0.5 mm of gap at T and 0.1 s of
activation against the paper's filter. Each case is one 6-s run.
"""

import functools

import pytest

from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.robustness import (
    TARGET_CASES,
    TARGETS,
    closest_approach_m,
    robust_cost,
    target_checks,
)
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate

pytestmark = pytest.mark.slow


@functools.cache
def _summary(**changes) -> dict:
    frozen = {k: list(v) if isinstance(v, tuple) else v for k, v in changes.items()}
    return summarize(simulate(Scenario(**frozen)))


def _run(changes: dict) -> dict:
    return _summary(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()}
    )


@pytest.mark.parametrize("case", TARGET_CASES)
def test_robust_meets_the_targets(case):
    summary = _run({**TARGET_CASES[case], "robust": True})
    assert closest_approach_m(summary) >= TARGETS.min_distance_m
    assert summary["final_table_gap_m"] <= TARGETS.final_table_gap_m
    assert summary["final_tool_error_m"] <= TARGETS.final_tool_error_m
    assert all(target_checks(summary).values())
    assert summary["qp_failures"] == 0
    assert summary["max_torque_over_limit_nm"] == 0.0


def test_the_paper_filter_misses_where_robust_does_not():
    """The cases are not trivial: without --robust the 0.3-kg payload goes
    into the table (95 mm in 0.2.0) and the mix misses its targets."""
    payload = _run({"payload_kg": 0.3})
    assert closest_approach_m(payload) < -0.05
    mix = _run(TARGET_CASES["mix, PTSf"])
    assert not all(target_checks(mix).values())


@pytest.mark.parametrize("method", [{}, {"filter": "esf", "rho": 4.0}])
def test_the_cost_of_robust_when_nothing_is_wrong(method):
    paper = _run(method)
    robust = _run({**method, "robust": True})
    cost = robust_cost(paper, robust)
    assert cost["gap within target"], cost
    assert cost["activation within target"], cost
    # The margin moves the end a little away from the boundary, never into it.
    assert 0 <= cost["gap_difference_m"] <= TARGETS.cost_gap_m
