"""``python -m ptsf_drake.tools.bench --scale --quick``: its figures make sense.

The quick variant (0 obstacles, then 3 with self-collision; 0.3 s simulated, twice)
runs through the bench's own dispatch and writes JSON and a plot. Its rows are
one per (arm sphere, obstacle or table) plus, with self-collision, one per
pair of spheres on two links that no joint connects and that are not across
a short link (``NEAR_JOINT_PAIRS``), counted here from the sphere model.
"""

import itertools
import json
import math

import pytest

from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.tools import bench, scale_bench
from ptsf_drake.tools.scale_bench import ARM_SPHERES, NEAR_JOINT_PAIRS, QUICK_RUNS


def _self_pairs() -> int:
    plant = MakeBaxterPlant()
    joined = {
        frozenset((j.parent_body().name(), j.child_body().name()))
        for j in (plant.get_joint(i) for i in plant.GetJointIndices())
    } | {frozenset(p) for p in NEAR_JOINT_PAIRS}
    links = [link for link, spheres in ARM_SPHERES.items() for _ in spheres]
    return sum(
        a != b and frozenset((a, b)) not in joined
        for a, b in itertools.combinations(links, 2)
    )


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("scale")
    argv = ["--scale", "--quick", "--duration", "0.3", "--repeats", "2"]
    argv += ["--output-dir", str(out)]
    assert bench.main([*argv, "--json", str(out / "copy.json")]) == 0
    return out, json.loads((out / "scale.json").read_text())


def test_quick_scale_bench_figures(quick):
    out, res = quick
    assert (out / "copy.json").read_text() == (out / "scale.json").read_text()
    assert (out / "scale_ticks.png").stat().st_size > 1000
    runs = res["runs"]
    assert [(r["obstacles"], r["self_collision"]) for r in runs] == list(QUICK_RUNS)
    spheres = sum(len(s) for s in ARM_SPHERES.values())
    assert spheres == 21
    for r in runs:
        pairs = _self_pairs() if r["self_collision"] else 0
        assert r["rows"] == spheres * (r["obstacles"] + 1) + pairs
        assert r["self_collision_rows"] == pairs
        # rows_solved: the rows given to the solver (0 on a tick that skips it).
        assert r["rows_solved"]["reported"]
        assert 0 <= r["rows_solved"]["median"] <= r["rows_solved"]["max"] <= r["rows"]
        assert r["ticks"] >= 2 * 300  # one per 1-ms period, in both repeats
        assert len(r["filtered_wall_s_runs"]) == 2
        assert 0 < r["tick"]["median_us"] <= r["tick"]["p90_us"]
        assert {"robot_terms", "qp_solve"} <= set(r["phases"])
        assert (
            sum(p["median_us"] for p in r["phases"].values())
            <= 1.5 * (r["tick"]["p90_us"])
        )
        assert r["filtered_cpu_s"] > 0 and r["unfiltered_cpu_s"] > 0
        rtf = r["real_time_factor"]
        assert rtf["filtered"] > 0 and rtf["unfiltered"] > 0
        assert r["filtered_over_unfiltered"] == pytest.approx(
            rtf["unfiltered"] / rtf["filtered"], rel=1e-9
        )
        for run in ("filtered", "unfiltered"):
            d = r["closest_distance"][run]
            assert math.isfinite(d["robot_obstacle_m"])
            assert math.isfinite(d["robot_robot_m"])
        filtered = r["closest_distance"]["filtered"]
        assert min(filtered.values()) >= -0.5e-3
    assert runs[1]["self_collision_rows"] > 80
    # The obstacles are on the way: without the filter the arm goes into one.
    assert runs[1]["closest_distance"]["unfiltered"]["robot_obstacle_m"] < -5e-3


def test_the_papers_tick_is_measured_beside_the_scale_runs(quick):
    """The yardstick of the 21-row tick: the paper's PTSf run (tool point,
    sphere and table), measured in the same process, one tick per period."""
    _, res = quick
    paper = res["paper"]
    assert paper["rows"] == 2
    assert 0 < paper["tick"]["median_us"] <= paper["tick"]["p90_us"]


def test_a_baseline_is_drawn_and_a_bad_one_is_refused(quick, tmp_path, capsys):
    out, res = quick
    from ptsf_drake.tools.scale_bench import load_baseline, save_plot

    assert load_baseline(str(out / "scale.json"))["runs"] == res["runs"]
    save_plot(res, tmp_path / "both.png", baseline=res)
    assert (tmp_path / "both.png").stat().st_size > 1000
    bad = tmp_path / "bad.json"
    bad.write_text('{"runs": [{"rows": 21}]}')
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--scale", "--quick", "--baseline", str(bad)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--baseline" in err and "bad.json" in err and "Traceback" not in err


def test_without_output_dir_it_writes_a_new_stamped_dir_under_out(
    quick, tmp_path, monkeypatch
):
    """Like python -m ptsf_drake.run: out/scale-<stamp>/, never the cwd."""
    _, res = quick
    monkeypatch.setattr(scale_bench, "run_scale", lambda *a, **k: dict(res))
    monkeypatch.chdir(tmp_path)
    assert bench.main(["--scale", "--quick"]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    (out,) = (tmp_path / "out").iterdir()
    assert out.name.startswith("scale-")
    assert sorted(p.name for p in out.iterdir()) == ["scale.json", "scale_ticks.png"]
