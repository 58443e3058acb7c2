"""Scenario sweeps: many variants of the study through any Executor.

Runs variants of a scenario (a grid or random draws over any of its numbers:
sphere position and radius, table height, filter gains, random initial
errors) through a ``concurrent.futures.Executor`` -- a local process pool by
default, or Dask's distributed scheduler -- with a progress bar, and writes
into the output directory:

  results.csv   one row per run: the swept values, status, outcome and the
                figures of merit of ``metrics.summarize``
  outcomes.png  the outcome of every run over the swept parameters (a
                generalised Fig. 10)
  sweep.json    the sweep itself: variants, executor, workers, wall time

A run that raises is recorded (status ``error`` and the message), not fatal.
Each worker builds the study's diagram once per structure and runs every
variant that changes only obstacle geometry or the initial state on it
(``StudyDiagramCache``: the geometry is the filter's context parameters);
other variants (gains, filter, T, ...) get their own diagram.
Parameters are dotted paths into ``Scenario`` (list items by index), e.g.
``c``, ``rho``, ``spheres.0.radius_m``, ``spheres.0.center_m.2``,
``planes.0.offset_m``; and ``initial_offset_seed`` (with
``initial_offset_std_rad``, default 0.01) draws a random initial joint error.

Examples:

  python -m ptsf_drake.tools.sweep --grid spheres.0.center_m.2=0.05:0.23:10 \\
      --grid filter=ptsf,esf --workers 2
  python -m ptsf_drake.tools.sweep --random 100 --seed 1 \\
      --uniform spheres.0.center_m.2=0.05:0.25 --uniform spheres.0.radius_m=0.1:0.18
  python -m ptsf_drake.tools.sweep --grid c=0.8,1.2,1.6 --dask local    # LocalCluster
  python -m ptsf_drake.tools.sweep --grid c=0.8,1.2,1.6 --dask tcp://scheduler.example:8786
"""

import argparse
import concurrent.futures as cf
import dataclasses
import itertools
import json
import math
import multiprocessing
import os
import socket
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ptsf_drake.baxter.diagram import StudyDiagramCache
from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.outputs import csv_text, stamped_dir
from ptsf_drake.baxter.scenario import (
    Scenario,
    load_scenario,
    make_obstacles,
    scenario_obstacles,
)
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.baxter.whole_arm import point_distances, point_moving_sphere_distances
from ptsf_drake.cli import exit_on_error, make_parser, positive_int
from ptsf_drake.errors import ConfigurationError, PtsfError

SEED_KEY = "initial_offset_seed"
STD_KEY = "initial_offset_std_rad"
DEFAULT_OFFSET_STD_RAD = 0.01

SAFETY_TOLERANCE_M = 5e-4
"""A run "collided" when the tool came closer than -0.5 mm to an obstacle."""
REACHED_TOLERANCE_M = 5e-3
"""A safe run "reached" the goal when its tool error at T is within 5 mm."""
OUTCOMES = ("reached", "not reached", "collided", "error")

DISTANCE_COLUMNS = (
    "min_sphere_distance_m",
    "min_table_gap_m",
    "min_moving_sphere_distance_m",
    "min_point_obstacle_distance_m",
)
"""The closest approaches a row may hold: the tool to the spheres, the
planes and the moving spheres (``summarize``), every control point to every
static obstacle (see :func:`run_variant`)."""
SUMMARIZED_KINDS = ("spheres", "planes")
"""The obstacle kinds whose distance to the tool ``summarize`` reports by kind."""

SUMMARY_COLUMNS = (
    "min_sphere_distance_m",
    "min_table_gap_m",
    "final_table_gap_m",
    "final_tool_error_m",
    "max_final_joint_error_deg",
    "activation_time_s",
    "qp_failures",
    "min_sigma_min_J",
    "wall_time_s",
    "filter_tick_median_us",
)


# ---- variants ---------------------------------------------------------------


def _walk(obj, part: str, path: str):
    if isinstance(obj, list):
        if not part.isdigit() or int(part) >= len(obj):
            raise ConfigurationError(
                f"parameter {path!r}: index {part!r} is not in 0..{len(obj) - 1}"
            )
        return obj[int(part)]
    if not dataclasses.is_dataclass(obj) or not hasattr(obj, part):
        fields = (
            [f.name for f in dataclasses.fields(obj)]
            if dataclasses.is_dataclass(obj)
            else []
        )
        raise ConfigurationError(
            f"parameter {path!r}: {part!r} is not a field"
            + (f"; fields are: {', '.join(fields)}" if fields else "")
        )
    return getattr(obj, part)


def _coerce(old, value, path: str):
    if isinstance(old, bool):
        if isinstance(value, str):
            if value.lower() not in ("true", "false"):
                raise ConfigurationError(f"{path}={value!r} must be true or false")
            return value.lower() == "true"
        return bool(value)
    if isinstance(old, int | float):
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise ConfigurationError(f"{path}={value!r} must be a number") from None
        if isinstance(old, float):
            return x
        if not x.is_integer():  # an integer field (a seed, a count)
            raise ConfigurationError(f"{path}={value!r} must be an integer")
        return int(x)
    if isinstance(old, str):
        return str(value)
    if isinstance(old, list) and all(isinstance(x, int | float) for x in old):
        if isinstance(value, str) or not hasattr(value, "__len__"):
            raise ConfigurationError(f"{path}={value!r} must be a list of numbers")
        return [_coerce(0.0, x, f"{path}[{i}]") for i, x in enumerate(value)]
    raise ConfigurationError(f"parameter {path!r} is not a number, flag or name")


def set_parameter(scenario: Scenario, path: str, value) -> None:
    """Sets the field at a dotted ``path`` (e.g. ``spheres.0.center_m.2``)."""
    parts = path.split(".")
    obj = scenario
    for part in parts[:-1]:
        obj = _walk(obj, part, path)
    leaf = parts[-1]
    old = _walk(obj, leaf, path)
    if isinstance(obj, list):
        obj[int(leaf)] = _coerce(old, value, path)
    else:
        setattr(obj, leaf, _coerce(old, value, path))


def apply_variant(
    base: Scenario, variant: Mapping, *, validate: bool = True
) -> Scenario:
    """A copy of ``base`` with the variant's values set (validated by default).

    Raises:
        ConfigurationError: a path is not a field of the scenario, a value has
            the wrong type, or (with ``validate``) a value is out of range.
    """
    scenario = base.replace()
    for path, value in variant.items():
        if path in (SEED_KEY, STD_KEY):
            continue
        set_parameter(scenario, path, value)
    if SEED_KEY in variant:
        std = float(variant.get(STD_KEY, DEFAULT_OFFSET_STD_RAD))
        rng = np.random.default_rng(int(variant[SEED_KEY]))
        scenario.initial_offset_rad = rng.normal(
            0.0, std, len(scenario.q_start)
        ).tolist()
    return scenario.validate() if validate else scenario


def grid(parameters: Mapping[str, Sequence]) -> list[dict]:
    """Every combination of the given values (the last parameter varies fastest)."""
    names = list(parameters)
    for name in names:
        if len(parameters[name]) == 0:
            raise ConfigurationError(f"parameter {name!r} has no values")
    return [
        dict(zip(names, values, strict=True))
        for values in itertools.product(*(parameters[n] for n in names))
    ]


def random_draws(
    ranges: Mapping[str, tuple[float, float]], n: int, *, seed: int = 0
) -> list[dict]:
    """``n`` variants drawn uniformly in each ``(low, high)`` range."""
    if not isinstance(n, int) or n < 1:
        raise ConfigurationError(f"n={n!r} must be a positive integer")
    rng = np.random.default_rng(seed)
    for name, (lo, hi) in ranges.items():
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ConfigurationError(
                f"range of {name!r}=({lo}, {hi}) needs low <= high"
            )
    return [
        {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in ranges.items()}
        for _ in range(n)
    ]


# ---- one run ----------------------------------------------------------------


def classify(summary: Mapping) -> str:
    """The outcome of a run: ``reached``, ``not reached`` or ``collided``.

    Collided: some guarded point came closer than -0.5 mm to an obstacle
    (the tool to spheres and planes, and with several control points or
    other kinds of obstacle, every point to every obstacle).
    """
    if closest_approach_m(summary) < -SAFETY_TOLERANCE_M:
        return "collided"
    if summary["final_tool_error_m"] <= REACHED_TOLERANCE_M:
        return "reached"
    return "not reached"


def closest_approach_m(row: Mapping) -> float:
    """The smallest of the row's :data:`DISTANCE_COLUMNS` (inf: none)."""
    distances = [
        row[k] for k in DISTANCE_COLUMNS if isinstance(row.get(k), int | float)
    ]
    return min(distances, default=math.inf)


_STUDIES = StudyDiagramCache()
"""This process's built diagrams (each worker has its own)."""


def run_variant(base: Scenario, variant: Mapping, index: int) -> dict:
    """Simulates one variant; never raises: a failure is a row with its message.

    Module-level so that process pools and Dask workers can pickle it. Runs
    on this process's diagram of the variant's structure (``_STUDIES``).
    """
    row = {"run": index, **dict(variant)}
    start = time.perf_counter()
    try:
        scenario = apply_variant(base, variant)
        log = simulate(scenario, study=_STUDIES.Get(scenario))
        summary = summarize(log, jerk=False)
        row.update({k: summary[k] for k in SUMMARY_COLUMNS if k in summary})
        if scenario.moving_spheres:
            row["min_moving_sphere_distance_m"] = summary[
                "min_moving_sphere_distance_m"
            ]
        others = [
            o
            for o in scenario_obstacles(scenario)
            if o.kind.key not in SUMMARIZED_KINDS
        ]
        if len(scenario.control_points) > 1 or others:
            # Every control point to every obstacle, moving spheres included,
            # from the logged q by forward kinematics (summarize covers the
            # tool, spheres, planes and moving spheres).
            points, obstacles = scenario.control_points, make_obstacles(scenario)
            closest = float(point_moving_sphere_distances(log, points).min())
            if obstacles:
                static = point_distances(log, points, obstacles=obstacles)
                closest = min(closest, float(static.min()))
            row["min_point_obstacle_distance_m"] = closest
            summary = {**summary, "min_point_obstacle_distance_m": closest}
        row["max_final_joint_error_deg"] = float(
            np.max(np.abs(summary["final_joint_error_deg"]))
        )
        row["status"] = "ok"
        row["outcome"] = classify(summary)
        row["error"] = ""
    except Exception as e:  # recorded, not fatal: the sweep goes on
        row["status"] = "error"
        row["outcome"] = "error"
        row["error"] = f"{type(e).__name__}: {e}".replace("\n", " ")[:500]
    row["run_seconds"] = time.perf_counter() - start
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


# ---- executors --------------------------------------------------------------


class SerialExecutor(cf.Executor):
    """Runs every task at submission, in this process (for debugging and tests)."""

    def submit(self, fn, /, *args, **kwargs):
        future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:
            future.set_exception(e)
        return future


def process_pool(max_workers: int | None = None) -> cf.ProcessPoolExecutor:
    """The default executor: a local pool of ``spawn`` ed processes.

    ``spawn`` (not ``fork``): a forked copy of a process that has started
    Drake's or Dask's threads can deadlock.
    """
    return cf.ProcessPoolExecutor(
        max_workers=max_workers, mp_context=multiprocessing.get_context("spawn")
    )


# ---- the sweep --------------------------------------------------------------


def run_sweep(
    variants: Sequence[Mapping],
    *,
    base: Scenario | None = None,
    executor: cf.Executor | None = None,
    max_workers: int | None = None,
    progress: bool = True,
    on_row: Callable[[dict], None] | None = None,
    run: Callable[[Scenario, Mapping, int], dict] | None = None,
) -> list[dict]:
    """Runs every variant of ``base`` through ``executor``; returns the rows.

    Args:
        variants: dicts of ``parameter path -> value`` (see :func:`grid`,
            :func:`random_draws`).
        base: the scenario varied (default: the paper's).
        executor: any ``concurrent.futures.Executor``, e.g. Dask's
            ``distributed.Client(...).get_executor()``. Default: a local
            process pool of ``max_workers`` (shut down at the end; an executor
            you pass is left running).
        progress: show a progress bar (tqdm, on stderr).
        on_row: called with each row as it completes (in completion order).
        run: what runs one variant, ``run(base, variant, index) -> row``
            (default :func:`run_variant`); a module-level function, so that
            process pools and Dask can pickle it, that never raises.

    Rows come back in variant order. Every variant's paths are checked before
    any run starts (a typo is an error at once); a value out of range, a run
    that raises, or a worker that dies is a row with status ``error``.
    """
    base = (base or Scenario()).validate()
    variants = [dict(v) for v in variants]
    for v in variants:
        apply_variant(base, v, validate=False)  # fail fast on a bad path
    run = run_variant if run is None else run
    own = executor is None
    if own:
        executor = process_pool(max_workers)
    rows: list[dict | None] = [None] * len(variants)
    try:
        futures = {executor.submit(run, base, v, i): i for i, v in enumerate(variants)}
        bar = None
        if progress:
            bar = tqdm(total=len(futures), unit="run", file=sys.stderr, desc="sweep")
        for future in cf.as_completed(futures):
            i = futures[future]
            try:
                row = future.result()
            except Exception as e:  # the worker itself died or was lost
                row = {
                    "run": i,
                    **variants[i],
                    "status": "error",
                    "outcome": "error",
                    "error": f"{type(e).__name__}: {e}"[:500],
                }
            rows[i] = row
            if on_row is not None:
                on_row(row)
            if bar is not None:
                failed = sum(r is not None and r["status"] != "ok" for r in rows)
                bar.set_postfix_str(f"errors {failed}", refresh=False)
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
    return rows  # type: ignore[return-value]


_COLOURS = {
    "reached": "tab:green",
    "not reached": "tab:orange",
    "collided": "tab:red",
    "error": "black",
}


def plot_outcomes(rows: Sequence[Mapping], parameters: Sequence[str], path) -> None:
    """The outcome of every run over the swept parameters (a generalised Fig. 10).

    Two or more numeric parameters: the first two are the axes, the colour is
    the tool error at T and the marker the outcome, one panel per combination
    of the swept non-numeric values (e.g. the filter). One numeric parameter:
    the tool error at T and the closest approach against it, coloured by
    outcome. None: the count of each outcome.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numeric = [
        p for p in parameters if all(isinstance(r.get(p), int | float) for r in rows)
    ]
    labels = [p for p in parameters if p not in numeric]
    markers = "osD^v<>PX*"
    groups = sorted({tuple(str(r.get(p)) for p in labels) for r in rows})
    marker_of = {g: markers[i % len(markers)] for i, g in enumerate(groups)}
    if len(numeric) >= 2:
        return _plot_plane(rows, numeric, labels, groups, path)
    if numeric:
        fig, axes = _plot_line(rows, numeric[0], labels, marker_of)
    else:
        fig, ax = plt.subplots(figsize=(6.4, 4.8), constrained_layout=True)
        counts = [sum(r["outcome"] == o for r in rows) for o in OUTCOMES]
        ax.bar(OUTCOMES, counts, color=[_COLOURS[o] for o in OUTCOMES])
        ax.set_ylabel("runs")
        axes = [ax]
    axes[0].legend(handles=_legend_handles(rows, labels, marker_of), fontsize=8)
    axes[0].set_title(f"{len(rows)} runs", fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_line(rows, px: str, labels, marker_of):
    """One numeric parameter ``px``: the tool error at T (top) and the closest
    approach (bottom) of each run against it; returns (figure, axes)."""
    import matplotlib.pyplot as plt

    def scatter(ax, x, y):
        for r in rows:
            g = tuple(str(r.get(p)) for p in labels)
            ax.scatter(
                x(r),
                y(r),
                c=_COLOURS[r["outcome"]],
                marker=marker_of[g],
                s=28,
                edgecolors="none",
            )

    def err_mm(r):
        ok = r["status"] == "ok"
        return 1e3 * r["final_tool_error_m"] if ok else math.nan

    def closest_mm(r):
        d = closest_approach_m(r)
        return 1e3 * d if math.isfinite(d) else math.nan

    fig, axes = plt.subplots(
        2, 1, figsize=(6.4, 6.0), sharex=True, constrained_layout=True
    )
    scatter(axes[0], lambda r: r[px], err_mm)
    axes[0].set_ylabel("tool error at T (mm)")
    axes[0].axhline(1e3 * REACHED_TOLERANCE_M, color="grey", lw=0.8, ls="--")
    scatter(axes[1], lambda r: r[px], closest_mm)
    axes[1].set_ylabel("closest approach (mm)")
    axes[1].axhline(-1e3 * SAFETY_TOLERANCE_M, color="grey", lw=0.8, ls="--")
    axes[1].set_xlabel(px)
    for r in rows:
        if r["status"] != "ok":
            for ax in axes:
                ax.axvline(r[px], color="black", lw=0.6)
    return fig, axes


def _legend_handles(rows, labels, marker_of) -> list:
    """One handle per outcome that occurs (with its count), then one marker
    per combination of the non-numeric swept values."""
    from matplotlib.lines import Line2D

    handles = [
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            color=_COLOURS[o],
            label=f"{o} ({sum(r['outcome'] == o for r in rows)})",
        )
        for o in OUTCOMES
        if any(r["outcome"] == o for r in rows)
    ]
    if labels:
        handles += [
            Line2D(
                [],
                [],
                ls="",
                marker=marker,
                color="grey",
                label=", ".join(f"{p}={v}" for p, v in zip(labels, g, strict=True)),
            )
            for g, marker in marker_of.items()
        ]
    return handles


_MARKERS = {"reached": "o", "not reached": "s", "collided": "X", "error": "x"}


def _plot_plane(rows, numeric, labels, groups, path) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.lines import Line2D

    px, py = numeric[:2]
    errors = [
        1e3 * r["final_tool_error_m"]
        for r in rows
        if r["status"] == "ok" and r["final_tool_error_m"] > 0
    ]
    norm = LogNorm(min(errors, default=0.1), max(max(errors, default=1.0), 1e-3))
    fig, axes = plt.subplots(
        1,
        len(groups),
        figsize=(5.2 * len(groups) + 1.2, 4.6),
        squeeze=False,
        sharey=True,
        constrained_layout=True,
    )
    mappable = None
    for ax, g in zip(axes[0], groups, strict=True):
        sel = [r for r in rows if tuple(str(r.get(p)) for p in labels) == g]
        for outcome in OUTCOMES:
            pts = [r for r in sel if r["outcome"] == outcome]
            if not pts:
                continue
            if outcome == "error":
                ax.scatter(
                    [r[px] for r in pts],
                    [r[py] for r in pts],
                    marker="x",
                    c="black",
                    s=30,
                )
                continue
            mappable = ax.scatter(
                [r[px] for r in pts],
                [r[py] for r in pts],
                c=[max(1e3 * r["final_tool_error_m"], norm.vmin) for r in pts],
                norm=norm,
                cmap="viridis",
                marker=_MARKERS[outcome],
                s=34,
                edgecolors="red" if outcome == "collided" else "none",
            )
        ax.set_xlabel(px)
        title = ", ".join(f"{p}={v}" for p, v in zip(labels, g, strict=True))
        ax.set_title(f"{title or 'all runs'} ({len(sel)})", fontsize=10)
    axes[0][0].set_ylabel(py)
    if mappable is not None:
        fig.colorbar(mappable, ax=axes[0].tolist(), label="tool error at T (mm)")
    handles = [
        Line2D(
            [],
            [],
            ls="",
            marker=_MARKERS[o],
            color="grey",
            label=f"{o} ({sum(r['outcome'] == o for r in rows)})",
        )
        for o in OUTCOMES
        if any(r["outcome"] == o for r in rows)
    ]
    axes[0][0].legend(handles=handles, fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---- command line -----------------------------------------------------------


def write_csv(rows: Sequence[Mapping], path: str | Path) -> None:
    """The sweep's rows as one CSV table (``ptsf_drake.baxter.outputs.read_csv``
    reads it back)."""
    Path(path).write_text(csv_text(rows))


def _parse_values(text: str) -> tuple[str, list]:
    """``name=a,b,c`` or ``name=start:stop:count`` (inclusive linspace)."""
    name, sep, spec = text.partition("=")
    if not sep or not name or not spec:
        raise argparse.ArgumentTypeError(
            f"{text!r} must be NAME=V1,V2,... or NAME=START:STOP:COUNT"
        )
    if spec.count(":") == 2:
        start, stop, count = spec.split(":")
        try:
            values = np.linspace(float(start), float(stop), int(count)).tolist()
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r}: START:STOP:COUNT must be two numbers and an integer"
            ) from None
        if int(count) < 1:
            raise argparse.ArgumentTypeError(f"{text!r}: COUNT must be >= 1")
        return name, values
    values = []
    for item in spec.split(","):
        try:
            values.append(float(item))
        except ValueError:
            values.append(item)
    return name, values


def _parse_range(text: str) -> tuple[str, tuple[float, float]]:
    name, sep, spec = text.partition("=")
    try:
        lo, hi = (float(x) for x in spec.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} must be NAME=LOW:HIGH") from None
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r} must be NAME=LOW:HIGH")
    return name, (lo, hi)


def _parser() -> argparse.ArgumentParser:
    parser = make_parser("python -m ptsf_drake.tools.sweep", __doc__)
    parser.add_argument(
        "--scenario",
        type=Path,
        metavar="FILE.yaml",
        help="the base scenario (default: the paper's)",
    )
    parser.add_argument(
        "--grid",
        type=_parse_values,
        action="append",
        default=[],
        metavar="NAME=VALUES",
        help="a grid axis: NAME=V1,V2,... or NAME=START:STOP:COUNT",
    )
    parser.add_argument(
        "--random",
        type=positive_int,
        metavar="N",
        help="draw N variants uniformly in the --uniform ranges "
        "(each combined with every --grid point)",
    )
    parser.add_argument(
        "--uniform",
        type=_parse_range,
        action="append",
        default=[],
        metavar="NAME=LOW:HIGH",
        help="a range for --random",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of --random")
    add_executor_arguments(parser)
    parser.add_argument(
        "--output-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where to write (default: a new out/sweep-* directory)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def variants_from_args(args) -> tuple[list[dict], list[str]]:
    """The variants of the command line, and the names of the swept parameters."""
    axes = dict(args.grid)
    points = grid(axes) if axes else [{}]
    if args.random is not None:
        if not args.uniform:
            raise ConfigurationError("--random needs at least one --uniform range")
        draws = random_draws(dict(args.uniform), args.random, seed=args.seed)
        points = [{**p, **d} for p in points for d in draws]
    elif args.uniform:
        raise ConfigurationError("--uniform needs --random N")
    if points == [{}]:
        raise ConfigurationError("nothing to sweep: give --grid or --random")
    names = list(axes) + [name for name, _ in args.uniform]
    return points, names


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--workers``, ``--executor`` and ``--dask``: what :func:`open_executor`
    takes, for a command-line tool."""
    parser.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="processes (or Dask LocalCluster workers); default: the CPU count",
    )
    parser.add_argument(
        "--executor",
        choices=("process", "serial"),
        default="process",
        help="local executor when --dask is not given",
    )
    parser.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run on Dask: 'local' starts a LocalCluster on "
        "127.0.0.1, anything else is a scheduler address",
    )


def open_executor(
    *, dask: str | None = None, executor: str = "process", workers: int | None = None
):
    """The executor the command-line tools run on: Dask (``dask`` = 'local'
    or a scheduler address), else ``executor`` = 'serial' or 'process' (a
    local pool of ``workers``, default every core).

    Returns ``(executor, kind, workers, closers)``: ``kind`` names it for the
    report; call each of ``closers`` when done.
    """
    if dask:
        client, closers = _dask_executor(dask, workers)
        workers = len(client.scheduler_info()["workers"])
        return client.get_executor(), f"dask {dask}", workers, closers
    if executor == "serial":
        return SerialExecutor(), "serial", 1, []
    workers = workers or os.cpu_count() or 1
    pool = process_pool(workers)
    return pool, "process pool", workers, [pool.shutdown]


def _dask_executor(address: str, workers: int | None):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise PtsfError(
            "--dask needs dask[distributed]: pip install 'ptsf_drake[sweep]'"
        ) from None
    if address == "local":
        cluster = LocalCluster(
            n_workers=workers or os.cpu_count() or 1,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        )
        client = Client(cluster)
        return client, [client.close, cluster.close]
    try:
        client = Client(address, timeout="10s")
    except OSError as e:  # TimeoutError included
        raise PtsfError(f"--dask {address!r}: no Dask scheduler there ({e})") from None
    return client, [client.close]


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    closers = []
    with exit_on_error(parser):
        try:
            base = load_scenario(args.scenario) if args.scenario else Scenario()
            variants, names = variants_from_args(args)
            out = args.output_dir or stamped_dir("sweep")
            if out.exists() and any(out.iterdir()):
                raise PtsfError(f"--output-dir {str(out)!r} already holds files")
            out.mkdir(parents=True, exist_ok=True)
            executor, kind, workers, closers = open_executor(
                dask=args.dask, executor=args.executor, workers=args.workers
            )
            start = time.perf_counter()
            rows = run_sweep(
                variants, base=base, executor=executor, progress=not args.quiet
            )
            wall = time.perf_counter() - start
        finally:
            for close in closers:
                close()
    write_csv(rows, out / "results.csv")
    plot_outcomes(rows, names, out / "outcomes.png")
    counts = {o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES}
    (out / "sweep.json").write_text(
        json.dumps(
            {
                "runs": len(rows),
                "outcomes": counts,
                "executor": kind,
                "workers": workers,
                "wall_time_s": wall,
                "parameters": names,
                "variants": variants,
            },
            indent=2,
        )
        + "\n"
    )
    print(
        f"{len(rows)} runs on {kind} ({workers} workers) in {wall:.1f} s: "
        + ", ".join(f"{n} {o}" for o, n in counts.items())
    )
    print(f"wrote {out}/results.csv, outcomes.png and sweep.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
