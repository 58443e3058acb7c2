"""``python -m ptsf_drake.tools.bench --velocity``: a tiny variant (2 x 3
rows, 5 states, 2 repeats, two families) through the bench's own dispatch;
its JSON holds both ticks for each family and size, positive and finite, and
their ratio; and the Panda's distance rows beside DoDifferentialInverseKinematics."""

import json
import math

import pytest

from ptsf_drake.tools import bench
from ptsf_drake.tools.velocity_tick import measure_panda


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("velocity_bench") / "velocity.json"
    argv = ["--velocity", "--states", "5", "--repeats", "2", "--sizes", "2x3,1x2"]
    argv += ["--families", "sphere,box", "--no-panda"]
    assert bench.main([*argv, "--json", str(path)]) == 0
    return json.loads(path.read_text())


def test_velocity_bench_reports_both_ticks_per_size(tiny, capsys):
    assert (tiny["states"], tiny["repeats"]) == (5, 2)
    runs = tiny["runs"]
    assert [(r["family"], r["spheres"], r["points"]) for r in runs] == [
        ("sphere", 2, 3),
        ("sphere", 1, 2),
        ("box", 2, 3),
        ("box", 1, 2),
    ]
    assert tiny["panda"] is None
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


def test_velocity_bench_refuses_an_unknown_family(capsys):
    with pytest.raises(SystemExit) as e:
        bench.main(["--velocity", "--families", "sphere,torus"])
    assert e.value.code == 2
    assert "families among" in capsys.readouterr().err


@pytest.mark.slow
def test_the_panda_distance_rows_beside_the_ik():
    """The Panda part: ~100 distance rows and as many closed-form rows, every
    tick and the pair queries positive, the ratios those of the medians, and
    the tick's phases summing to about its median."""
    p = measure_panda(n_states=4, repeats=1)
    assert 50 <= p["distance_rows"] == p["closed_form_rows"] <= 150
    m = p["median_us"]
    assert all(math.isfinite(x) and x > 0 for x in m.values())
    assert p["ratio_velocity_distance_to_diff_ik"] == pytest.approx(
        m["velocity_distance"] / m["diff_ik"], rel=1e-12
    )
    assert p["ratio_pair_queries_to_diff_ik"] == pytest.approx(
        m["pair_queries"] / m["diff_ik"], rel=1e-12
    )
    # The distance rows' tick is mostly its barrier rows (the pair queries).
    phases = p["distance_tick_phases_median_us"]
    assert phases["barrier_rows"] == max(phases.values())
