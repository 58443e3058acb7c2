"""The obstacle-height study (paper Fig. 10): the PTSf with the sphere lowered.

The paper lowers the sphere's centre by 120 mm (the tool then passes over
it) and by 67 mm (the tool gets stuck on it, safely). This module sweeps the
shift ``dz`` from 0 down to -0.15 m and classifies each run (see
:func:`classify`) as passing *under* the sphere, passing *over* it, or
*stuck* (missing the goal at T). From the command line::

    python -m ptsf_drake.run --height-study [--dz-step 0.005] [--output-dir DIR]

writes into DIR::

    height_study.md, .csv   one row per shift
    figures/                fig10_paths (dz = -0.12 and -0.067), fig10_outcomes
    runs/dz_<mm>/           summary.json and log.npz of the two featured shifts
"""

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ptsf_drake.baxter import plots
from ptsf_drake.baxter.compare import ESF_HIGH, PTSF
from ptsf_drake.baxter.diagram import MakeStudyDiagram
from ptsf_drake.baxter.metrics import index_at
from ptsf_drake.baxter.outputs import csv_text, run_one, write_outputs, write_run
from ptsf_drake.baxter.scenario import Scenario, method_label
from ptsf_drake.baxter.simulation import SimulationLog
from ptsf_drake.errors import ConfigurationError

FEATURED_DZ_M = (-0.12, -0.067)
"""The paper's two cases, Fig. 10 (a) and (b); always part of the sweep."""


def sweep_values(
    step_m: float = 0.005, lowest_m: float = -0.15, featured=FEATURED_DZ_M
) -> list[float]:
    """Shifts 0, -step, ... down to ``lowest_m``, plus the featured ones."""
    if not (np.isfinite(step_m) and 0 < step_m <= abs(lowest_m)):
        raise ConfigurationError(
            f"dz step={step_m!r} must be in (0, {abs(lowest_m)}] m"
        )
    n = int(np.floor(abs(lowest_m) / step_m + 1e-9))
    values = {round(-k * step_m, 6) for k in range(n + 1)}
    values |= {round(float(v), 6) for v in featured}
    return sorted(values, reverse=True)


def lowered(base: Scenario, dz_m: float) -> Scenario:
    """``base`` with every sphere's centre moved by ``dz_m`` vertically."""
    scenario = base.replace()
    for sphere in scenario.spheres:
        sphere.center_m[2] += dz_m
    return scenario.validate()


def classify(
    log: SimulationLog, *, stuck_tolerance_m: float = 0.02, sphere: int = 0
) -> dict:
    """How the tool got past sphere ``sphere``.

    - ``stuck``: the tool error at T exceeds ``stuck_tolerance_m`` (it did
      not reach the goal C; the filter kept it on the sphere);
    - otherwise ``over`` or ``under``: the sign of the tool's height above the
      sphere's centre at the tick where the tool is horizontally closest to
      the centre (where it passes the sphere).

    Returns ``outcome``, ``crossing_dz_m`` (that height) and
    ``crossing_time_s``.
    """
    c = np.asarray(log.scenario.spheres[sphere].center_m)
    horizontal = np.linalg.norm(log.p_tool[:, :2] - c[:2], axis=1)
    k = int(np.argmin(horizontal))
    height = float(log.p_tool[k, 2] - c[2])
    k_T = index_at(log, log.scenario.duration_s)
    error = float(np.linalg.norm(log.p_tool[k_T] - log.p_tool_desired[k_T]))
    if error > stuck_tolerance_m:
        outcome = "stuck"
    else:
        outcome = "over" if height > 0 else "under"
    return {
        "outcome": outcome,
        "crossing_dz_m": height,
        "crossing_time_s": float(log.t[k]),
    }


def run_height_study(
    base: Scenario | None = None,
    dz_values: Sequence[float] | None = None,
    *,
    keep_logs: Sequence[float] = FEATURED_DZ_M,
    quiet: bool = False,
) -> tuple[list[dict], dict[float, SimulationLog]]:
    """Runs ``base`` (default: the paper's, PTSf) for each sphere shift.

    Shows one progress bar for the sweep unless ``quiet``. Returns one row per
    shift (the classification and the figures of merit) and the logs of the
    shifts in ``keep_logs`` (by shift). The diagram is built once: each shift
    only moves the sphere, a parameter of the filter's context; the jerk
    figures are computed for the kept runs only.
    """
    base = (base or Scenario()).validate()
    dz_values = sweep_values() if dz_values is None else list(dz_values)
    keep = {round(float(v), 6) for v in keep_logs}
    study = MakeStudyDiagram(base)
    rows, logs = [], {}
    bar = None
    if not quiet:
        bar = tqdm(
            total=len(dz_values), desc="height study", unit="run", file=sys.stderr
        )
    try:
        for dz in dz_values:
            if bar is not None:
                bar.set_postfix_str(f"dz = {dz * 1e3:+.1f} mm")
            kept = round(float(dz), 6) in keep
            log, summary = run_one(
                lowered(base, dz), quiet=True, study=study, jerk=kept
            )
            rows.append(
                {
                    "sphere_dz_m": float(dz),
                    **classify(log),
                    "min_sphere_distance_m": summary["min_sphere_distance_m"],
                    "min_table_gap_m": summary["min_table_gap_m"],
                    "final_tool_error_m": summary["final_tool_error_m"],
                    "final_table_gap_m": summary["final_table_gap_m"],
                    "qp_failures": summary["qp_failures"],
                }
            )
            if kept:
                logs[round(float(dz), 6)] = (log, summary)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return rows, logs


def format_markdown(rows: Sequence[dict]) -> str:
    lines = [
        "| sphere dz (mm) | outcome | height at crossing (mm) | "
        "min dist. sphere (mm) | min table gap (mm) | tool error at T (mm) | "
        "QP failures |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['sphere_dz_m'] * 1e3:.1f} | {r['outcome']} | "
            f"{r['crossing_dz_m'] * 1e3:.1f} | "
            f"{r['min_sphere_distance_m'] * 1e3:.2f} | "
            f"{r['min_table_gap_m'] * 1e3:.2f} | "
            f"{r['final_tool_error_m'] * 1e3:.2f} | {r['qp_failures']} |"
        )
    return "\n".join(lines) + "\n"


def write_figures(rows, logs, directory: Path, formats=("png", "svg")) -> list[Path]:

    paths = plots.save_figure(
        plots.plot_height_outcomes(rows, featured_dz_m=FEATURED_DZ_M),
        directory,
        "fig10_outcomes",
        formats,
    )
    by_dz = {r["sphere_dz_m"]: r for r in rows}
    cases = []
    for dz, (log, _) in sorted(logs.items(), reverse=True):
        outcome = by_dz.get(dz, {}).get("outcome", "?")
        cases.append(
            (
                f"sphere lowered {-dz * 1e3:.0f} mm: passes {outcome}"
                if outcome != "stuck"
                else f"sphere lowered {-dz * 1e3:.0f} mm: stuck",
                plots.Series(
                    label=method_label(log.scenario.filter, rho=log.scenario.rho),
                    colour=PTSF.colour
                    if log.scenario.filter == "ptsf"
                    else ESF_HIGH.colour,
                    log=log,
                ),
            )
        )
    if cases:
        paths += plots.save_figure(
            plots.plot_height_paths(cases), directory, "fig10_paths", formats
        )
    return paths


def save_height_study(path: Path, rows, logs, overwrite: bool) -> str:
    """Writes the table, the figures and every run into ``path``; returns the
    Markdown table."""
    table = format_markdown(rows)

    def write_runs(directory: Path):
        for dz, (log, summary) in logs.items():
            write_run(directory / f"dz_{dz * 1e3:+.0f}mm", log, summary)

    write_outputs(
        path,
        {
            "height_study.md": lambda p: p.write_text(table),
            "height_study.csv": lambda p: p.write_text(csv_text(rows)),
            "runs": write_runs,
            "figures": lambda p: write_figures(rows, logs, p),
        },
        overwrite,
    )
    return table
