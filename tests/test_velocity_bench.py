"""``python -m ptsf_drake.tools.bench --velocity``: a tiny variant (2 x 3
rows, 5 states, 2 repeats) through the bench's own dispatch; its JSON holds
both ticks for each size, positive and finite, and their ratio."""

import json
import math

import pytest

from ptsf_drake.tools import bench


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("velocity_bench") / "velocity.json"
    argv = ["--velocity", "--states", "5", "--repeats", "2", "--sizes", "2x3,1x2"]
    assert bench.main([*argv, "--json", str(path)]) == 0
    return json.loads(path.read_text())


def test_velocity_bench_reports_both_ticks_per_size(tiny, capsys):
    assert (tiny["states"], tiny["repeats"]) == (5, 2)
    runs = tiny["runs"]
    assert [(r["spheres"], r["points"]) for r in runs] == [(2, 3), (1, 2)]
    for r in runs:
        # The rows safe at the start, at most spheres x points.
        assert 0 < r["rows"] <= r["spheres"] * r["points"]
        for name in ("torque", "velocity"):
            median = r[f"{name}_median_us"]
            lo, hi = r[f"{name}_median_spread_us"]
            assert math.isfinite(median) and 0 < lo <= hi
            assert math.isfinite(r[f"{name}_cpu_median_us"])
            assert r[f"{name}_cpu_median_us"] > 0
            assert 0.0 <= r[f"{name}_solved_share"] <= 1.0
            assert 0.0 <= r[f"{name}_rows_solved_mean"] <= r["rows"]
        assert r["ratio_velocity_to_torque"] == pytest.approx(
            r["velocity_median_us"] / r["torque_median_us"], rel=1e-12
        )
        assert r["cpu_ratio_velocity_to_torque"] == pytest.approx(
            r["velocity_cpu_median_us"] / r["torque_cpu_median_us"], rel=1e-12
        )
    # The nominal pushes into the spheres: both filters solve on some ticks.
    assert runs[0]["torque_solved_share"] > 0 and runs[0]["velocity_solved_share"] > 0


def test_velocity_bench_refuses_bad_sizes(capsys):
    with pytest.raises(SystemExit) as e:
        bench.main(["--velocity", "--sizes", "3by7"])
    assert e.value.code == 2
    assert "spheres x points" in capsys.readouterr().err
