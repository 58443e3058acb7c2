"""The paper's comparison (Section V): PTSf, high- and low-gain ESf.

Runs the same scenario with each method, then writes the figures (the
paper's Figs. 3-9, see ``plots.py``) and a table of the figures of merit as
Markdown and CSV. From the command line::

    python -m ptsf_drake.run --compare [--output-dir DIR]
    python -m ptsf_drake.run --compare --command velocity   # velocity-commanded

The nominal controller without a filter is always run too: it is drawn as
the "what the filter prevents" baseline, and the jerk the filter adds is
measured against it (``metrics.jerk_summary``).

writes into DIR::

    table.md, table.csv     one row per method
    figures/               fig3_tool_path ... fig9_jerk, .png and .svg
                           (velocity: fig5_filter_velocity, jerk of the command)
    runs/<method>/         summary.json and log.npz of each run
    replay.html            the runs in Meshcat, side by side, labelled
"""

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ptsf_drake.baxter import plots
from ptsf_drake.baxter.metrics import (
    commanded_acceleration,
    jerk_summary,
    joint_jerk,
    torque_beyond_gravity,
)
from ptsf_drake.baxter.model import EFFORT_LIMITS_NM
from ptsf_drake.baxter.outputs import csv_text, run_one, write_outputs, write_run
from ptsf_drake.baxter.plots import Series
from ptsf_drake.baxter.scenario import Scenario, method_label
from ptsf_drake.baxter.simulation import SimulationLog
from ptsf_drake.baxter.velocity_study import (
    check_velocity_scenario,
    command_jerk,
    filter_acts,
    simulate_velocity,
    summarize_velocity,
)
from ptsf_drake.baxter.visualization import write_comparison_replay
from ptsf_drake.errors import PtsfError


@dataclass(frozen=True)
class Method:
    """A method of the comparison: which filter, which gain, how drawn."""

    key: str
    """Short name: the run's directory and the table's first column."""
    filter: str
    """``ptsf``, ``esf`` or ``none``."""
    colour: str
    """Its colour in every figure."""
    rho: float | None = None
    """The ESf gain (None: the scenario's)."""
    qualifier: str = ""
    """Words before its name in the legend (``high-gain``)."""

    @property
    def label(self) -> str:
        """Legend label: the qualifier and the
        :func:`~ptsf_drake.baxter.scenario.method_label` (``PTSf``,
        ``high-gain ESf (rho = 4)``)."""
        name = method_label(self.filter, rho=self.rho)
        return f"{self.qualifier} {name}" if self.qualifier else name

    def scenario(self, base: Scenario) -> Scenario:
        """``base`` run with this method (the base's obstacles, T, gains c...)."""
        changes = {"filter": self.filter}
        if self.rho is not None:
            changes["rho"] = self.rho
        return base.replace(**changes).validate()


PTSF = Method("ptsf", "ptsf", "#1f77b4")
ESF_HIGH = Method("esf_high", "esf", "#d62728", rho=4.0, qualifier="high-gain")
ESF_LOW = Method("esf_low", "esf", "#2ca02c", rho=1.5, qualifier="low-gain")
NOMINAL = Method("nominal", "none", "#7f7f7f")
PAPER_METHODS = (PTSF, ESF_HIGH, ESF_LOW)
"""The three methods of the paper's Section V, with its gains."""
ALL_METHODS = (*PAPER_METHODS, NOMINAL)
"""The paper's methods and the nominal controller alone."""


@dataclass
class MethodRun:
    """One method's run: the log, its summary and the derived jerk."""

    method: Method
    log: SimulationLog
    summary: dict
    jerk_t: np.ndarray
    jerk: np.ndarray
    torque_beyond_gravity: np.ndarray
    active: np.ndarray | None = None
    """Velocity runs: per jerk row, whether the filter acts (``Series.active``)."""

    def series(self):
        return Series(
            label=self.method.label,
            colour=self.method.colour,
            log=self.log,
            jerk_t=self.jerk_t,
            jerk=self.jerk,
            active=self.active,
        )


def run_methods(
    base: Scenario | None = None,
    methods: Sequence[Method] = ALL_METHODS,
    *,
    quiet: bool = False,
    command: str = "torque",
) -> dict[str, MethodRun]:
    """Runs each method on ``base`` (default: the paper's scenario).

    Shows one progress bar per run unless ``quiet``. Returns the runs by key.
    If a method without a filter is among them (it runs first), every
    filtered run's summary also gets ``peak_early_filter_jerk_rad_s3``, the
    jerk beyond that paired run's (``metrics.jerk_summary``). ``command``
    ``"velocity"``: the velocity-commanded arm (:func:`run_velocity_methods`).
    """
    if command == "velocity":
        return run_velocity_methods(base, methods, quiet=quiet)
    if command != "torque":
        raise PtsfError(f"command={command!r} must be 'torque' or 'velocity'")
    base = (base or Scenario()).validate()
    keys = [m.key for m in methods]
    if len(set(keys)) != len(keys):
        raise PtsfError(f"method keys {keys} must be distinct")
    order = sorted(methods, key=lambda m: m.filter != "none")
    runs, nominal_jerk = {}, None
    for method in order:
        log, summary = run_one(method.scenario(base), quiet=quiet)
        nu = commanded_acceleration(log)
        jerk_t, jerk = joint_jerk(log, nu)
        if method.filter == "none" and nominal_jerk is None:
            nominal_jerk = jerk
        elif nominal_jerk is not None:
            summary.update(jerk_summary(log, nu, nominal_jerk))
        runs[method.key] = MethodRun(
            method=method,
            log=log,
            summary=summary,
            jerk_t=jerk_t,
            jerk=jerk,
            torque_beyond_gravity=torque_beyond_gravity(log),
        )
        if not quiet:
            print(f"  {method.label}: done in {log.wall_time_s:.1f} s", file=sys.stderr)
    return {m.key: runs[m.key] for m in methods}


def run_velocity_methods(
    base: Scenario | None = None,
    methods: Sequence[Method] = ALL_METHODS,
    *,
    quiet: bool = False,
) -> dict[str, MethodRun]:
    """:func:`run_methods` on the velocity-commanded arm (``velocity_study``):
    the summaries of ``summarize_velocity``, the jerk of the command
    (``command_jerk``), and with a method without a filter
    ``peak_early_filter_jerk_rad_s3``, the largest ``|jerk - nominal jerk|``
    before T/2 where the filter acts."""
    base = check_velocity_scenario((base or Scenario()).validate())
    keys = [m.key for m in methods]
    if len(set(keys)) != len(keys):
        raise PtsfError(f"method keys {keys} must be distinct")
    order = sorted(methods, key=lambda m: m.filter != "none")
    runs, nominal_jerk = {}, None
    for method in order:
        scenario = method.scenario(base)
        if quiet:
            log = simulate_velocity(scenario)
        else:
            print(f"  {method.label} (velocity)...", file=sys.stderr, flush=True)
            log = simulate_velocity(scenario)
        summary = summarize_velocity(log)
        jerk_t, jerk = command_jerk(log)
        active = filter_acts(log)
        if method.filter == "none" and nominal_jerk is None:
            nominal_jerk = jerk
        elif nominal_jerk is not None:
            early = active & (jerk_t < 0.5 * scenario.duration_s)
            summary["peak_early_filter_jerk_rad_s3"] = (
                float(np.abs(jerk - nominal_jerk)[early].max()) if early.any() else None
            )
        runs[method.key] = MethodRun(
            method=method,
            log=log,
            summary=summary,
            jerk_t=jerk_t,
            jerk=jerk,
            torque_beyond_gravity=torque_beyond_gravity(log),
            active=active,
        )
        if not quiet:
            print(f"  {method.label}: done in {log.wall_time_s:.1f} s", file=sys.stderr)
    return {m.key: runs[m.key] for m in methods}


# ---- the table ---------------------------------------------------------------

CLIP_WINDOW_S = (3.4, 4.0)
"""Where mu2 saturates (3.6 s with the paper's hard clip, 3.32-3.81 s with the
default blend): the PTSf's and the nominal controller's k0 jump there with
the hard clip."""


def peak_jerk_between(run: MethodRun, start_s: float, end_s: float) -> float | None:
    """``max_j max_k |jerk[k, j]|`` over the ticks ``start_s <= t_k < end_s``,
    whether the filter acts or not (the nominal controller's gains saturate
    too); None without a jerk or a tick in the window."""
    if run.jerk is None:
        return None
    window = (run.jerk_t >= start_s) & (run.jerk_t < end_s)
    return float(np.abs(run.jerk[window]).max()) if window.any() else None


def _mm(x):
    return None if x is None else 1e3 * x


def _columns():
    """(CSV key, Markdown header, value of a MethodRun, Markdown format)."""
    limits = np.asarray(EFFORT_LIMITS_NM)
    return [
        (
            "min_sphere_distance_mm",
            "min dist. sphere (mm)",
            lambda r: _mm(r.summary["min_sphere_distance_m"]),
            "{:.2f}",
        ),
        (
            "min_table_gap_mm",
            "min table gap (mm)",
            lambda r: _mm(r.summary["min_table_gap_m"]),
            "{:.2f}",
        ),
        (
            "table_gap_at_T_mm",
            "table gap at T (mm)",
            lambda r: _mm(r.summary["final_table_gap_m"]),
            "{:.2f}",
        ),
        (
            "tool_error_at_T_mm",
            "tool error at T (mm)",
            lambda r: _mm(r.summary["final_tool_error_m"]),
            "{:.2f}",
        ),
        (
            "max_joint_error_at_T_deg",
            "max joint error at T (deg)",
            lambda r: float(np.max(np.abs(r.summary["final_joint_error_deg"]))),
            "{:.3f}",
        ),
        (
            "joint_of_max_error",
            "joint of the max error at T",
            lambda r: int(np.argmax(np.abs(r.summary["final_joint_error_deg"]))) + 1,
            "{:d}",
        ),
        (
            "activation_time_s",
            "activation (s)",
            lambda r: r.summary["activation_time_s"],
            "{:.3f}",
        ),
        (
            "peak_early_jerk_rad_s3",
            "peak early jerk (rad/s^3)",
            lambda r: r.summary["peak_early_jerk_rad_s3"],
            "{:.2f}",
        ),
        (
            "peak_early_filter_jerk_rad_s3",
            "peak early jerk added by the filter (rad/s^3)",
            lambda r: r.summary.get("peak_early_filter_jerk_rad_s3"),
            "{:.2f}",
        ),
        (
            "peak_clip_jerk_rad_s3",
            "peak jerk 3.4-4.0 s, around the mu2 saturation (rad/s^3)",
            lambda r: peak_jerk_between(r, *CLIP_WINDOW_S),
            "{:.2f}",
        ),
        (
            "peak_torque_nm",
            "peak abs torque (N m)",
            lambda r: float(np.max(r.summary["max_abs_torque_nm"])),
            "{:.1f}",
        ),
        (
            "peak_torque_beyond_gravity_fraction",
            "peak abs torque - gravity / limit",
            lambda r: float(
                np.max(np.abs(r.torque_beyond_gravity).max(axis=0) / limits)
            ),
            "{:.2f}",
        ),
        ("qp_failures", "QP failures", lambda r: r.summary["qp_failures"], "{:d}"),
    ]


def comparison_rows(runs: dict[str, MethodRun]) -> list[dict]:
    """One dict per run: ``method`` and the figures of merit (CSV keys, units
    in the names; None where a quantity does not apply)."""
    rows = []
    for key, run in runs.items():
        row = {"method": key}
        for name, _, fn, _ in _columns():
            row[name] = fn(run)
        rows.append(row)
    return rows


def format_markdown(rows: Sequence[dict], runs: dict[str, MethodRun]) -> str:
    """The comparison as a Markdown table: one row per figure of merit, one
    column per method (the CSV has the transpose)."""
    labels = [runs[row["method"]].method.label for row in rows]
    lines = [
        "| figure of merit | " + " | ".join(labels) + " |",
        "|---|" + "---:|" * len(rows),
    ]
    for name, header, _, fmt in _columns():
        cells = ["n/a" if row[name] is None else fmt.format(row[name]) for row in rows]
        lines.append(f"| {header} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---- figures and files -------------------------------------------------------


def write_figures(
    runs: dict[str, MethodRun], directory: Path, formats: Sequence[str] = ("png", "svg")
) -> list[Path]:
    """Figs. 3-9 of the runs into ``directory``; returns the files written."""
    series = [r.series() for r in runs.values()]
    filtered = [r.series() for r in runs.values() if r.method.filter != "none"]
    if series[0].log.command == "velocity":  # Fig. 5 of the velocity command
        fig5 = {"fig5_filter_velocity": plots.plot_filter_velocity(filtered)}
    else:
        fig5 = {"fig5_filter_torque": plots.plot_filter_torque(filtered)}
    figures = {
        "fig3_tool_path": plots.plot_tool_path(series),
        "fig4_distance": plots.plot_distance(series),
        **fig5,
        "fig6_joints": plots.plot_joints(series),
        "fig7_errors": plots.plot_errors(series),
        "fig8_torques": plots.plot_torques(series, EFFORT_LIMITS_NM),
        "fig8_torque_detail": plots.plot_torque_detail(series),
        "fig9_jerk": plots.plot_jerk(filtered),
    }
    paths = []
    for name, fig in figures.items():
        paths += plots.save_figure(fig, directory, name, formats)
    return paths


def save_comparison(path: Path, runs: dict[str, MethodRun], overwrite: bool) -> str:
    """Writes the table, the figures and every run into ``path``; returns the
    Markdown table."""
    rows = comparison_rows(runs)
    table = format_markdown(rows, runs)

    def write_runs(directory: Path):
        for key, run in runs.items():
            write_run(directory / key, run.log, run.summary)

    write_outputs(
        path,
        {
            "table.md": lambda p: p.write_text(table),
            "table.csv": lambda p: p.write_text(csv_text(rows)),
            "runs": write_runs,
            "figures": lambda p: write_figures(runs, p),
            "replay.html": lambda p: _write_replay(runs, p),
        },
        overwrite,
    )
    return table


def _write_replay(runs: dict[str, MethodRun], path: Path) -> None:
    """The runs in Meshcat, side by side, each under its label."""
    try:
        write_comparison_replay({r.method.label: r.log for r in runs.values()}, path)
    except RuntimeError as e:  # e.g. Meshcat cannot open a local socket
        print(f"warning: replay.html not written: {e}", file=sys.stderr)
