"""The bench's breakdown of the closed loop (ptsf_drake/tools/bench.py)."""

import pytest

import ptsf_drake.tools.bench as bench
from ptsf_drake.baxter.scenario import Scenario


class _Clock:
    """A fake perf_counter that moves only when told."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class _Work:
    clock: _Clock

    def outer(self):
        self.clock.now += 1.0
        self.inner()
        self.clock.now += 0.5
        self.inner()

    def inner(self):
        self.clock.now += 2.0


def test_exclusive_timers_subtract_nested_calls(monkeypatch):
    """outer: 1.5 s of its own around two 2-s inner calls; exclusive times
    1.5 and 4.0, which add up to the 5.5 s elapsed."""
    clock = _Clock()
    monkeypatch.setattr(bench.time, "perf_counter", clock)
    _Work.clock = clock
    original = _Work.__dict__["inner"]
    groups = {"outer": [(_Work, "outer")], "inner": [(_Work, "inner")]}
    with bench._exclusive_timers(groups) as totals:
        _Work().outer()
    assert totals == {"outer": 1.5, "inner": 4.0}
    assert _Work.__dict__["inner"] is original  # restored


def test_exclusive_timers_restore_on_error():
    original = _Work.__dict__["outer"]
    with (
        pytest.raises(RuntimeError),
        bench._exclusive_timers({"outer": [(_Work, "outer")]}),
    ):
        raise RuntimeError
    assert _Work.__dict__["outer"] is original


def test_the_breakdown_adds_up_and_replays_the_loop():
    """On 0.3 s of the paper's loop: the replayed plant follows the loop's
    motion exactly (same torques, same steps), every callback group was
    timed, and the parts add up to the loop (framework is the remainder of
    the loop without loggers)."""
    res = bench.measure_loop_breakdown(Scenario(sim_duration_s=0.3), 1)
    assert res["replay_final_q_error_rad"] == 0.0
    per = {k: v["median"] for k, v in res["per_tick_us"].items()}
    for part in ("filter_tick", "filter_outside_tick", "nominal_controller"):
        assert per[part] > 0.0, part
    assert per["reference"] > 0.0
    total = sum(per[k] for k in bench.BREAKDOWN_PARTS)
    assert total == pytest.approx(per["loop"], rel=1e-9)
    assert res["x_plant"]["plant_step"]["median"] == 1.0
    assert any("framework" in line for line in bench.format_breakdown(res))
