"""Scenario sweeps: variants, the executors (serial, process pool, Dask), the
table and the CLI. Runs are 0.3-s versions of the study (about 0.05 s each).

Physics checks use the nominal controller alone (``filter=none``): its tool
path does not depend on the obstacles, so the closest approach to the sphere
must drop by exactly the radius added; and every executor must reproduce, to
the last digit, what a direct ``simulate`` of the same scenario gives.
"""

import concurrent.futures as cf
import subprocess
import sys
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import pytest

from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.outputs import csv_text, read_csv
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.tools.sweep import (
    SerialExecutor,
    apply_variant,
    grid,
    open_executor,
    random_draws,
    run_sweep,
    set_parameter,
)

SHORT = Scenario(duration_s=0.3, sim_duration_s=0.3)
RADII = [0.10, 0.13, 0.16]


def test_grid_is_the_cartesian_product_last_fastest():
    v = grid({"c": [1.0, 2.0], "spheres.0.radius_m": [0.1, 0.2, 0.3]})
    assert len(v) == 6
    assert v[0] == {"c": 1.0, "spheres.0.radius_m": 0.1}
    assert v[1] == {"c": 1.0, "spheres.0.radius_m": 0.2}
    assert v[5] == {"c": 2.0, "spheres.0.radius_m": 0.3}


def test_random_draws_are_reproducible_and_in_range():
    ranges = {"planes.0.offset_m": (-0.1, -0.02), "rho": (1.0, 5.0)}
    a = random_draws(ranges, 50, seed=3)
    assert a == random_draws(ranges, 50, seed=3)
    assert a != random_draws(ranges, 50, seed=4)
    for name, (lo, hi) in ranges.items():
        x = np.array([d[name] for d in a])
        assert np.all((x >= lo) & (x <= hi)) and x.std() > 0.1 * (hi - lo)


def test_apply_variant_sets_nested_fields_and_names_bad_paths():
    s = apply_variant(SHORT, {"spheres.0.center_m.2": 0.1, "filter": "esf"})
    assert s.spheres[0].center_m == [0.70, -0.42, 0.1] and s.filter == "esf"
    assert SHORT.spheres[0].center_m[2] == 0.23  # the base is not modified
    with pytest.raises(ConfigurationError, match="'radius' is not a field"):
        apply_variant(SHORT, {"spheres.0.radius": 0.1})
    with pytest.raises(ConfigurationError, match=r"index '3' is not in 0\.\.0"):
        apply_variant(SHORT, {"spheres.3.radius_m": 0.1})
    with pytest.raises(ConfigurationError, match="rho='fast' must be a number"):
        apply_variant(SHORT, {"rho": "fast"})


def test_initial_offset_seed_draws_a_reproducible_offset():
    a = apply_variant(SHORT, {"initial_offset_seed": 7, "initial_offset_std_rad": 0.02})
    b = apply_variant(SHORT, {"initial_offset_seed": 7, "initial_offset_std_rad": 0.02})
    c = apply_variant(SHORT, {"initial_offset_seed": 8, "initial_offset_std_rad": 0.02})
    assert a.initial_offset_rad == b.initial_offset_rad != c.initial_offset_rad
    assert 0.005 < np.std(a.initial_offset_rad) < 0.05


@pytest.fixture(scope="module")
def serial_rows():
    variants = grid({"filter": ["none"], "spheres.0.radius_m": RADII})
    # A value out of range and a sphere swallowing the start: both recorded.
    variants += [{"c": -1.0}, {"spheres.0.center_m": [0.6, -0.7, 0.0]}]
    return variants, run_sweep(
        variants, base=SHORT, executor=SerialExecutor(), progress=False
    )


def test_failures_are_recorded_and_the_sweep_goes_on(serial_rows):
    _, rows = serial_rows
    assert [r["status"] for r in rows] == ["ok", "ok", "ok", "error", "error"]
    assert "c=-1.0 must be > 0" in rows[3]["error"]
    assert "UnsafeInitialStateError" in rows[4]["error"]


def test_sweep_values_reach_the_simulation(serial_rows):
    variants, rows = serial_rows
    d = [r["min_sphere_distance_m"] for r in rows[:3]]
    # Nominal controller: same path for every radius.
    np.testing.assert_allclose(np.diff(d), -np.diff(RADII), atol=1e-12)
    direct = summarize(simulate(apply_variant(SHORT, variants[1])))
    assert rows[1]["min_sphere_distance_m"] == direct["min_sphere_distance_m"]
    assert rows[1]["final_tool_error_m"] == direct["final_tool_error_m"]


def test_csv_round_trip(serial_rows, tmp_path):
    _, rows = serial_rows
    (tmp_path / "r.csv").write_text(csv_text(rows))
    back = read_csv(tmp_path / "r.csv")
    assert len(back) == len(rows)
    for a, b in zip(rows, back, strict=True):
        assert b["status"] == a["status"]
        if a["status"] == "ok":
            assert b["min_sphere_distance_m"] == pytest.approx(
                a["min_sphere_distance_m"], rel=1e-15
            )


@pytest.mark.slow  # a process pool (8 s)
def test_process_pool_gives_the_serial_results(serial_rows):
    variants, rows = serial_rows
    pooled = run_sweep(variants[:3], base=SHORT, max_workers=2, progress=False)
    for a, b in zip(rows[:3], pooled, strict=True):
        assert b["min_sphere_distance_m"] == a["min_sphere_distance_m"]
    assert len({r["worker"] for r in pooled} - {rows[0]["worker"]}) >= 1


@pytest.mark.slow  # a local Dask cluster (4 s)
def test_dask_local_cluster_gives_the_serial_results(serial_rows):
    distributed = pytest.importorskip("distributed")
    variants, rows = serial_rows
    with (
        distributed.LocalCluster(
            n_workers=1,
            threads_per_worker=2,
            processes=False,
            dashboard_address=None,
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        got = run_sweep(
            variants, base=SHORT, executor=client.get_executor(), progress=False
        )
    assert [r["status"] for r in got] == [r["status"] for r in rows]
    for a, b in zip(rows[:3], got[:3], strict=True):
        assert b["min_sphere_distance_m"] == a["min_sphere_distance_m"]


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "ptsf_drake.tools.sweep", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


@pytest.mark.slow  # a sweep through the CLI (7 s)
def test_cli_writes_the_table_figure_and_summary(tmp_path):
    out = tmp_path / "sweep"
    r = _cli(
        "--grid",
        "filter=none",
        "--grid",
        "duration_s=0.3",
        "--grid",
        "sim_duration_s=0.3",
        "--grid",
        "spheres.0.radius_m=0.1:0.16:3",
        "--grid",
        "planes.0.offset_m=-0.06,-0.05",
        "--executor",
        "serial",
        "--output-dir",
        str(out),
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "6 runs on serial" in r.stdout
    rows = read_csv(out / "results.csv")
    assert sorted({row["spheres.0.radius_m"] for row in rows}) == [0.1, 0.13, 0.16]
    assert (out / "outcomes.png").stat().st_size > 10_000
    assert "sweep" in r.stderr  # the progress bar


@pytest.mark.parametrize(
    "args, message",
    [
        (["--grid", "spheres.0.radius=0.1"], "'radius' is not a field"),
        (["--grid", "c"], "must be NAME=V1,V2"),
        (["--random", "5"], "--random needs at least one --uniform"),
        ([], "nothing to sweep"),
    ],
)
def test_cli_bad_arguments_exit_2_with_one_line(args, message, tmp_path):
    r = _cli(*args, "--output-dir", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1 and message in errors[0] and errors[0] == lines[-1]
    assert "Traceback" not in r.stderr


class _LosesRunOne(SerialExecutor):
    """An executor whose second task dies with its worker."""

    def __init__(self):
        self.count = 0

    def submit(self, fn, /, *args, **kwargs):
        self.count += 1
        if self.count == 2:
            future = cf.Future()
            future.set_exception(BrokenProcessPool("worker died"))
            return future
        return super().submit(fn, *args, **kwargs)


def test_a_lost_worker_is_a_recorded_failure():
    variants = grid({"filter": ["none"], "spheres.0.radius_m": RADII})
    seen = []
    rows = run_sweep(
        variants,
        base=SHORT,
        executor=_LosesRunOne(),
        progress=False,
        on_row=seen.append,
    )
    assert [r["status"] for r in rows] == ["ok", "error", "ok"]
    assert "BrokenProcessPool: worker died" in rows[1]["error"]
    assert rows[1]["spheres.0.radius_m"] == RADII[1]
    assert sorted(r["run"] for r in seen) == [0, 1, 2]


def test_runs_guarding_several_points_report_every_points_distance():
    """The forearm sphere: the tool stays clear, the unguarded forearm does not."""
    from ptsf_drake.baxter.whole_arm import ARM_POINTS, FOREARM_SPHERE

    base = Scenario(spheres=[FOREARM_SPHERE])
    points = [ARM_POINTS[0], ARM_POINTS[3]]  # tool and lower forearm
    # Nominal controller: the tool passes far from the sphere, the forearm not.
    rows = run_sweep(
        [{"filter": "none"}],
        base=base.replace(control_points=points),
        executor=SerialExecutor(),
        progress=False,
    )
    (row,) = rows
    assert row["min_sphere_distance_m"] > 0.15  # the tool, as summarize has it
    assert row["min_point_obstacle_distance_m"] < -0.01  # the forearm goes in
    assert row["outcome"] == "collided"


@pytest.mark.slow  # a Dask cluster of two processes (22 s)
def test_cli_on_a_two_process_dask_cluster_on_loopback(serial_rows, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "dask"
    r = _cli(
        "--grid",
        "filter=none",
        "--grid",
        "duration_s=0.3",
        "--grid",
        "sim_duration_s=0.3",
        "--grid",
        "spheres.0.radius_m=0.1,0.13,0.16",
        "--dask",
        "local",
        "--workers",
        "2",
        "--quiet",
        "--output-dir",
        str(out),
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "3 runs on dask local (2 workers)" in r.stdout
    rows = read_csv(out / "results.csv")
    _, serial = serial_rows
    for a, b in zip(serial[:3], rows, strict=True):
        assert b["min_sphere_distance_m"] == pytest.approx(
            a["min_sphere_distance_m"], rel=1e-15
        )


def test_integer_fields_stay_integers():
    """A seed given as 3.0 (a grid of floats, a CSV) is the integer 3; 2.5 is
    refused, naming the field."""
    scenario = Scenario()
    set_parameter(scenario, "noise_seed", 3.0)
    assert scenario.noise_seed == 3 and isinstance(scenario.noise_seed, int)
    scenario.validate()
    with pytest.raises(ConfigurationError, match=r"noise_seed=2\.5 must be an integer"):
        set_parameter(scenario, "noise_seed", 2.5)


def test_open_executor_gives_what_the_tools_report():
    executor, kind, workers, closers = open_executor(executor="serial")
    assert (kind, workers, closers) == ("serial", 1, [])
    assert executor.submit(pow, 2, 5).result() == 32
    executor, kind, workers, closers = open_executor(executor="process", workers=2)
    try:
        assert (kind, workers) == ("process pool", 2)
        assert executor.submit(pow, 3, 3).result() == 27
    finally:
        for close in closers:
            close()
    with pytest.raises(RuntimeError):  # shut down by its closer
        executor.submit(pow, 2, 2)
