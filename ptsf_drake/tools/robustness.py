"""The robustness study: the paper's filters against a real arm's errors.

Runs, through the sweep machinery (:func:`ptsf_drake.tools.sweep.run_sweep`:
a local process pool, any ``concurrent.futures.Executor``, or Dask), one
mismatch at a time against the exact model:

  payload_kg                 0 .. 0.5 kg at the tool, unknown to the controller
  controller_damping_scale   0.8 .. 1.2 (the model's joint damping / the plant's)
  friction_nm                0 .. 1 N m of Coulomb friction on every joint
  velocity_noise_std_rad_s   0 .. 0.05 rad/s on the measured joint velocities

for the PTSf, the ESf (rho = 4) and the ESf (rho = 1.5), each as in the paper
and with ``--robust``; then the real-arm target cases with ``--robust``
(``ptsf_drake.baxter.robustness``), a known payload from 1.5 to 2 kg with the
torques clamped at 50/15 N m and the filter knowing the limits, and the
experiment preset (``--experiment``: friction and noise) for the paper's
three filters, to check the two claims of the paper's Section V. Writes into
the output directory:

  results.csv     one row per run: its group, case, mismatch and value, the
                  figures of merit of summary.json
  mismatch.png    closest approach, table gap at T and tool error at T
                  against each mismatch, paper filters and --robust
  torque_limits.png  the torque-limit case against the payload
  robustness.md   the tables: targets, the cost of --robust, each mismatch,
                  the torque limits, the two claims, each with its verdict
  study.json      the runs' count, executor, workers, wall time, verdicts

Examples:

  python -m ptsf_drake.tools.robustness --workers 2
  python -m ptsf_drake.tools.robustness --quick          # 40 runs
  python -m ptsf_drake.tools.robustness --dask local
"""

import argparse
import functools
import json
import math
import sys
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.outputs import csv_text, stamped_dir
from ptsf_drake.baxter.robustness import (
    TARGET_CASES,
    TARGETS,
    TORQUE_LIMIT_CASE,
    closest_approach_m,
    conservatism_claim,
    experiment_changes,
    fuzziness_claim,
    robust_cost,
    target_checks,
)
from ptsf_drake.baxter.scenario import Scenario, method_label, scenario_to_dict
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.cli import exit_on_error, make_parser
from ptsf_drake.errors import ConfigurationError, PtsfError
from ptsf_drake.tools.sweep import (
    add_executor_arguments,
    apply_variant,
    open_executor,
    run_sweep,
)

METHODS = {
    "ptsf": {"filter": "ptsf"},
    "esf4": {"filter": "esf", "rho": 4.0},
    "esf1.5": {"filter": "esf", "rho": 1.5},
}
"""The paper's three filters, by short name."""

AXES = {
    "payload_kg": (0.0, 0.1, 0.2, 0.3, 0.4, 0.5),
    "controller_damping_scale": (0.8, 0.9, 1.0, 1.1, 1.2),
    "friction_nm": (0.0, 0.25, 0.5, 0.75, 1.0),
    "velocity_noise_std_rad_s": (0.0, 0.01, 0.02, 0.03, 0.05),
}
"""The mismatches and their values (friction: the same on every joint)."""
QUICK_AXES = {
    "payload_kg": (0.0, 0.3),
    "controller_damping_scale": (1.2,),
    "friction_nm": (0.5,),
    "velocity_noise_std_rad_s": (0.02,),
}
AXIS_LABELS = {
    "payload_kg": "unknown payload (kg)",
    "controller_damping_scale": "controller damping / plant damping",
    "friction_nm": "unmodelled friction (N m, every joint)",
    "velocity_noise_std_rad_s": "velocity noise (rad/s)",
}
TORQUE_LIMIT_PAYLOADS_KG = (1.5, 1.6, 1.7, 1.8, 1.9, 2.0)
NOISE_SEEDS = (0, 1, 2)
"""The noisy target cases are also run with these noise seeds, with and
without the margin (the targets themselves use the default seed, 0)."""
QUICK_TORQUE_LIMIT_PAYLOADS_KG = (1.5,)

ROW_COLUMNS = (
    "min_sphere_distance_m",
    "min_table_gap_m",
    "final_table_gap_m",
    "final_tool_error_m",
    "activation_time_s",
    "safety_margin_m",
    "qp_failures",
    "qp_uncertified_fallbacks",
    "qp_relaxed_ticks",
    "max_violation_rad_s2",
    "unreachable_row_ticks",
    "torque_limit_ticks",
    "max_torque_over_limit_nm",
    "wall_time_s",
)
"""The summary.json figures each row keeps (and ``torque_fuzziness_nm_<j>``)."""


def axis_changes(axis: str, value: float) -> dict:
    """The scenario changes of one mismatch value."""
    if axis == "friction_nm":
        return {"friction_nm": [float(value)] * 7}
    return {axis: float(value)}


@dataclass(frozen=True)
class Case:
    """One run of the study: its scenario changes and where it is reported."""

    changes: dict
    labels: tuple = ()
    """``(group, name, method, robust, axis, value)`` for every place the run
    is reported (a run may serve several: the exact model is every axis's 0)."""


@dataclass
class Plan:
    """The study's runs, each scenario once, and the places they fill."""

    cases: list[Case] = field(default_factory=list)
    _index: dict = field(default_factory=dict, repr=False)

    def add(self, changes: dict, **label) -> None:
        """Adds a run of ``changes`` (to the paper's scenario) reported under
        ``label`` (group, name, method, robust, axis, value); a scenario
        already planned is not run twice."""
        key = _canonical(changes)
        entry = (
            label["group"],
            label.get("name", ""),
            label.get("method", ""),
            bool(label.get("robust", False)),
            label.get("axis", ""),
            label.get("value", math.nan),
        )
        i = self._index.get(key)
        if i is None:
            self._index[key] = len(self.cases)
            self.cases.append(Case(dict(changes), (entry,)))
        else:
            case = self.cases[i]
            self.cases[i] = Case(case.changes, (*case.labels, entry))


def _canonical(changes: Mapping) -> str:
    """The scenario that top-level ``changes`` make of the paper's, as text:
    equal for equal scenarios (0 and 0.0 alike)."""

    def number(x, like):
        if isinstance(x, bool) or not isinstance(x, int | float):
            return x
        return (
            int(x) if isinstance(like, int) and not isinstance(like, bool) else float(x)
        )

    fields = {**_paper_fields()}
    for key, value in changes.items():
        if key not in fields:
            raise ConfigurationError(f"{key!r} is not a top-level Scenario field")
        like = fields[key]
        fields[key] = (
            [number(x, 0.0) for x in value]
            if isinstance(value, list)
            else number(value, like)
        )
    return json.dumps(fields, sort_keys=True, default=str)


@functools.cache
def _paper_fields() -> dict:
    return scenario_to_dict(Scenario())


def plan_study(
    *,
    axes: Mapping[str, Sequence[float]] = AXES,
    methods: Sequence[str] = tuple(METHODS),
    targets: bool = True,
    torque_limit_payloads_kg: Sequence[float] = TORQUE_LIMIT_PAYLOADS_KG,
    experiment: bool = True,
    noise_seeds: Sequence[int] = NOISE_SEEDS,
) -> Plan:
    """Every run of the study (see the module docstring), each scenario once."""
    plan = Plan()
    for method in methods:
        for robust in (False, True):
            for axis, values in axes.items():
                for value in values:
                    changes = {**METHODS[method], **axis_changes(axis, value)}
                    if robust:
                        changes["robust"] = True
                    plan.add(
                        changes,
                        group="mismatch",
                        method=method,
                        robust=robust,
                        axis=axis,
                        value=value,
                    )
        if method in ("ptsf", "esf4"):  # the cost of --robust, exact model
            for robust in (False, True):
                changes = {**METHODS[method], **({"robust": True} if robust else {})}
                plan.add(changes, group="cost", method=method, robust=robust)
    if targets:
        for name, changes in TARGET_CASES.items():
            changes = {"filter": "ptsf", **changes, "robust": True}
            method = "esf4" if changes.get("filter") == "esf" else "ptsf"
            plan.add(changes, group="target", name=name, method=method, robust=True)
            if "velocity_noise_std_rad_s" not in changes:
                continue
            # Other noise draws, with the margin and without it.
            for seed in noise_seeds:
                for margin in (0.0, None):
                    extra = {"noise_seed": seed}
                    if margin is not None:
                        extra["robust_margin_rad_s2"] = margin
                    plan.add(
                        {**changes, **extra},
                        group="noise seeds" if margin is None else "no margin",
                        name=name,
                        method=method,
                        robust=True,
                        value=seed,
                    )
    for i, kg in enumerate(torque_limit_payloads_kg):
        case = {**TORQUE_LIMIT_CASE, "payload_kg": kg, "controller_payload_kg": kg}
        plan.add(case, group="torque limits", method="ptsf", value=kg)
        if i in (0, len(torque_limit_payloads_kg) - 1):  # the filter not knowing
            plan.add(
                {**case, "torque_limits": False},
                group="torque limits, unknown to the filter",
                method="ptsf",
                value=kg,
            )
    if experiment:
        preset = experiment_changes()
        for method in METHODS:
            plan.add(dict(METHODS[method]), group="claims", name="exact", method=method)
            plan.add(
                {**METHODS[method], **preset},
                group="claims",
                name="experiment",
                method=method,
            )
            plan.add(
                {**METHODS[method], "friction_nm": preset["friction_nm"]},
                group="claims",
                name="friction only",
                method=method,
            )
            plan.add(
                {
                    **METHODS[method],
                    "velocity_noise_std_rad_s": preset["velocity_noise_std_rad_s"],
                },
                group="claims",
                name="noise only",
                method=method,
            )
    return plan


# ---- one run ------------------------------------------------------------------


def run_case(base: Scenario, variant: Mapping, index: int) -> dict:
    """Simulates one variant; returns its row. Never raises (a failure is a
    row with status ``error``). Module-level, for process pools and Dask."""
    row = {"run": index}
    start = time.perf_counter()
    try:
        summary = summarize(simulate(apply_variant(base, variant)))
        row.update({k: summary[k] for k in ROW_COLUMNS})
        row["closest_approach_m"] = closest_approach_m(summary)
        for j, value in enumerate(summary["torque_fuzziness_nm"]):
            row[f"torque_fuzziness_nm_{j}"] = value
        row["status"] = "ok"
        row["error"] = ""
    except Exception as e:  # recorded, not fatal
        row["status"] = "error"
        row["error"] = "".join(traceback.format_exception_only(e)).strip()[:500]
    row["run_seconds"] = time.perf_counter() - start
    return row


def run_study(
    plan: Plan,
    *,
    base: Scenario | None = None,
    executor=None,
    max_workers: int | None = None,
    progress: bool = True,
) -> list[dict]:
    """Runs every case of ``plan`` (changes to ``base``, default the paper's
    scenario) through :func:`run_sweep`; returns one row per place a run is
    reported (group, name, method, robust, axis, value and the run's
    figures)."""
    variants = [case.changes for case in plan.cases]
    results = run_sweep(
        variants,
        base=base,
        executor=executor,
        max_workers=max_workers,
        progress=progress,
        run=run_case,
    )
    rows = []
    for case, result in zip(plan.cases, results, strict=True):
        for group, name, method, robust, axis, value in case.labels:
            rows.append(
                {
                    "group": group,
                    "case": name,
                    "method": method,
                    "robust": robust,
                    "mismatch": axis,
                    "value": value,
                    **{k: v for k, v in result.items() if k != "run"},
                    "run": result.get("run"),
                }
            )
    return rows


# ---- what the rows show -------------------------------------------------------


def _select(rows, **match) -> list[dict]:
    return [r for r in rows if all(r.get(k) == v for k, v in match.items())]


def _one(rows, **match) -> dict | None:
    found = _select(rows, **match)
    return found[0] if found else None


def _fuzziness(row: Mapping) -> list[float]:
    return [row[f"torque_fuzziness_nm_{j}"] for j in range(7)]


def verdicts(rows: Sequence[Mapping]) -> dict:
    """The study's verdicts: every target case, the cost of ``--robust``, the
    two claims (None where the study did not run them)."""
    out: dict = {"targets": {}, "cost": {}, "claims": {}}
    for row in _select(rows, group="target", status="ok"):
        out["targets"][row["case"]] = target_checks(row)
    for method in ("ptsf", "esf4"):
        paper = _one(rows, group="cost", method=method, robust=False, status="ok")
        robust = _one(rows, group="cost", method=method, robust=True, status="ok")
        if paper and robust:
            out["cost"][method] = robust_cost(paper, robust)
    claims = {r["case"] + "/" + r["method"]: r for r in _select(rows, group="claims")}
    if {"exact/esf1.5", "experiment/esf1.5"} <= claims.keys():
        out["claims"]["conservatism"] = conservatism_claim(
            claims["exact/esf1.5"], claims["experiment/esf1.5"]
        )
    if all(f"experiment/{m}" in claims for m in METHODS):

        def fuzz(name):
            return {
                method_label(**_filter_of(m)): {
                    "torque_fuzziness_nm": _fuzziness(claims[f"{name}/{m}"])
                }
                for m in METHODS
            }

        out["claims"]["fuzziness"] = fuzziness_claim(
            fuzz("experiment"), quiet=fuzz("exact")
        )
    return out


def _filter_of(method: str) -> dict:
    spec = METHODS[method]
    return {"filter_name": spec["filter"], "rho": spec.get("rho")}


def _label(method: str, robust: bool = False) -> str:
    name = method_label(**_filter_of(method))
    return f"{name}, robust" if robust else name


def _mm(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{1e3 * x:.2f}"


def _seconds(x, spec: str = ".3f") -> str:
    return "never" if x is None else format(x, spec)


def _outcome(row: Mapping) -> str:
    """A plain verdict of one run against the real-arm targets."""
    if row.get("status") != "ok":
        return "error: " + row.get("error", "")
    if not math.isfinite(row["final_tool_error_m"]) or row["final_tool_error_m"] > 1:
        return "diverges"
    checks = target_checks(row)
    missed = [k for k, ok in checks.items() if not ok]
    return "meets the targets" if not missed else "misses: " + ", ".join(missed)


def markdown(rows: Sequence[Mapping], wall_time_s: float | None = None) -> str:
    """The study's tables (robustness.md)."""
    v = verdicts(rows)
    out = ["# Robustness study", ""]
    if wall_time_s is not None:
        runs = len({r["run"] for r in rows})
        out += [f"{runs} runs in {wall_time_s:.0f} s.", ""]
    t = TARGETS
    out += [
        "Distances in mm: closest approach of the tool to the sphere and the "
        "table (negative: penetration), table gap at T, tool error at T. "
        f"Targets with --robust: closest >= {1e3 * t.min_distance_m:g}, gap at "
        f"T <= {1e3 * t.final_table_gap_m:g}, tool error at T <= "
        f"{1e3 * t.final_tool_error_m:g}.",
        "",
    ]
    targets = _select(rows, group="target")
    if targets:
        out += [
            "## Issue 11's targets (--robust)",
            "",
            "| case | filter | sphere min | table min | gap at T | tool error at T"
            " | verdict |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in targets:
            out.append(
                f"| {r['case']} | {_label(r['method'])} | "
                f"{_mm(r.get('min_sphere_distance_m'))} | "
                f"{_mm(r.get('min_table_gap_m'))} | "
                f"{_mm(r.get('final_table_gap_m'))} | "
                f"{_mm(r.get('final_tool_error_m'))} | {_outcome(r)} |"
            )
        out.append("")
    seeds = _select(rows, group="noise seeds") + _select(rows, group="no margin")
    if seeds:
        out += [
            "## The noisy cases over noise seeds: the margin's effect",
            "",
            "--robust with its margin, and with the margin set to 0 (the "
            "estimator alone): closest approach / gap at T / tool error at T, mm",
            "",
            "| case | seed | with the margin | without | verdict with / without |",
            "|---|---|---|---|---|",
        ]
        for name in dict.fromkeys(r["case"] for r in seeds):
            for seed in sorted({r["value"] for r in seeds if r["case"] == name}):
                pair = [
                    _one(seeds, group=g, case=name, value=seed)
                    for g in ("noise seeds", "no margin")
                ]
                cells = [
                    "n/a"
                    if r is None or r["status"] != "ok"
                    else f"{_mm(r['closest_approach_m'])} / "
                    f"{_mm(r['final_table_gap_m'])} / {_mm(r['final_tool_error_m'])}"
                    for r in pair
                ]
                verdict = " / ".join("n/a" if r is None else _outcome(r) for r in pair)
                out.append(
                    f"| {name} | {seed:g} | {cells[0]} | {cells[1]} | {verdict} |"
                )
        out.append("")
    if v["cost"]:
        out += [
            "## The cost of --robust when nothing is wrong",
            "",
            "| filter | gap at T, paper | gap at T, robust | difference | "
            "activation, paper (s) | robust (s) | difference (s) | verdict |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for method, c in v["cost"].items():
            paper = _one(rows, group="cost", method=method, robust=False)
            robust = _one(rows, group="cost", method=method, robust=True)
            ok = c["gap within target"] and c["activation within target"]
            out.append(
                f"| {_label(method)} | {_mm(paper['final_table_gap_m'])} | "
                f"{_mm(robust['final_table_gap_m'])} | "
                f"{_mm(c['gap_difference_m'])} | "
                f"{_seconds(paper['activation_time_s'])} | "
                f"{_seconds(robust['activation_time_s'])} | "
                f"{_seconds(c['activation_difference_s'], '+.3f')} | "
                f"{'within' if ok else 'NOT within'} 0.5 mm and 0.1 s |"
            )
        out.append("")
    for axis in AXES:
        axis_rows = _select(rows, group="mismatch", mismatch=axis)
        if not axis_rows:
            continue
        configs = sorted(
            {(r["method"], r["robust"]) for r in axis_rows},
            key=lambda mr: (list(METHODS).index(mr[0]), mr[1]),
        )
        out += [
            f"## {AXIS_LABELS[axis]}",
            "",
            "closest approach / gap at T / tool error at T, mm",
            "",
            "| value | " + " | ".join(_label(m, r) for m, r in configs) + " |",
            "|---|" + "---|" * len(configs),
        ]
        for value in sorted({r["value"] for r in axis_rows}):
            cells = []
            for m, rb in configs:
                r = _one(axis_rows, method=m, robust=rb, value=value)
                cells.append(
                    "n/a"
                    if r is None or r["status"] != "ok"
                    else f"{_mm(r['closest_approach_m'])} / "
                    f"{_mm(r['final_table_gap_m'])} / {_mm(r['final_tool_error_m'])}"
                )
            out.append(f"| {value:g} | " + " | ".join(cells) + " |")
        out.append("")
    limit_rows = _select(rows, group="torque limits") + _select(
        rows, group="torque limits, unknown to the filter"
    )
    if limit_rows:
        out += [
            "## Torque limits: a known payload, torques clamped at 50/15 N m",
            "",
            "| payload (kg) | filter knows the limits | sphere min | table min | "
            "gap at T | tool error at T | relaxed ticks | max violation (rad/s^2)"
            " | ticks at a limit | torque over a limit (N m) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(limit_rows, key=lambda r: (r["value"], r["group"])):
            out.append(
                f"| {r['value']:g} | {'yes' if r['group'] == 'torque limits' else 'no'}"
                f" | {_mm(r['min_sphere_distance_m'])} | {_mm(r['min_table_gap_m'])}"
                f" | {_mm(r['final_table_gap_m'])} | {_mm(r['final_tool_error_m'])}"
                f" | {r['qp_relaxed_ticks']} | {r['max_violation_rad_s2']:.3g} | "
                f"{r['torque_limit_ticks']} | {r['max_torque_over_limit_nm']:.3g} |"
            )
        out.append("")
    claims = v["claims"]
    if "conservatism" in claims:
        c = claims["conservatism"]
        out += [
            "## Claim: with friction the low-gain ESf is more conservative",
            "",
            "ESf (rho = 1.5): exact model against the experiment preset "
            "(friction and noise).",
            "",
            "| | gap at T | tool error at T | closest approach |",
            "|---|---|---|---|",
            f"| simulation | {_mm(c['gap_at_T_simulation_m'])} | "
            f"{_mm(c['tool_error_at_T_simulation_m'])} | "
            f"{_mm(c['closest_approach_simulation_m'])} |",
            f"| experiment preset | {_mm(c['gap_at_T_experiment_m'])} | "
            f"{_mm(c['tool_error_at_T_experiment_m'])} | "
            f"{_mm(c['closest_approach_experiment_m'])} |",
            "",
            f"Holds here (gap and tool error at T both larger): "
            f"{'yes' if c['holds'] else 'no'}.",
            "",
        ]
    if "fuzziness" in claims:
        c = claims["fuzziness"]
        joints = range(7)
        out += [
            "## Claim: noise makes the torques of all methods about equally fuzzy",
            "",
            "Torque fuzziness (N m per joint: a robust std of the torque's "
            "second difference, metrics.torque_fuzziness) under the experiment "
            "preset; in the last rows, the same filters on the exact model, "
            "without noise or friction.",
            "",
            "| filter | " + " | ".join(f"joint {j + 1}" for j in joints) + " |",
            "|---|" + "---|" * 7,
        ]
        for name, values in c["fuzziness_nm"].items():
            out.append(
                f"| {name} | " + " | ".join(f"{values[j]:.3f}" for j in joints) + " |"
            )
        out.append(
            "| largest / smallest | "
            + " | ".join(f"{x:.2f}" for x in c["ratio_per_joint"])
            + " |"
        )
        for name, values in c["quiet_fuzziness_nm"].items():
            out.append(
                f"| {name}, no noise | "
                + " | ".join(f"{values[j]:.0e}" for j in joints)
                + " |"
            )
        out += [
            "",
            f"Holds here (every ratio <= 1.5): {'yes' if c['holds'] else 'no'}.",
            "",
        ]
    return "\n".join(out)


# ---- figures ------------------------------------------------------------------

_COLOURS = {"ptsf": "tab:blue", "esf4": "tab:orange", "esf1.5": "tab:green"}


def plot_mismatch(rows: Sequence[Mapping], path) -> None:
    """Closest approach, gap at T and tool error at T (mm, symlog) against
    each mismatch: one column per mismatch, solid lines --robust, dashed the
    paper's filters; grey lines: the targets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_present = [a for a in AXES if _select(rows, group="mismatch", mismatch=a)]
    metrics = (
        ("closest_approach_m", "closest approach (mm)", TARGETS.min_distance_m),
        ("final_table_gap_m", "table gap at T (mm)", TARGETS.final_table_gap_m),
        ("final_tool_error_m", "tool error at T (mm)", TARGETS.final_tool_error_m),
    )
    fig, grid = plt.subplots(
        len(metrics),
        max(len(axes_present), 1),
        figsize=(3.6 * max(len(axes_present), 1) + 1, 8.4),
        squeeze=False,
        sharey="row",
        constrained_layout=True,
    )
    for col, axis in enumerate(axes_present):
        for row_i, (key, ylabel, target) in enumerate(metrics):
            ax = grid[row_i][col]
            for method in METHODS:
                for robust in (False, True):
                    pts = sorted(
                        (r["value"], r[key])
                        for r in _select(
                            rows,
                            group="mismatch",
                            mismatch=axis,
                            method=method,
                            robust=robust,
                            status="ok",
                        )
                    )
                    if not pts:
                        continue
                    x, y = zip(*pts, strict=True)
                    ax.plot(
                        x,
                        1e3 * np.asarray(y, dtype=float),
                        color=_COLOURS[method],
                        ls="-" if robust else "--",
                        marker="o" if robust else "x",
                        ms=4,
                        label=_label(method, robust),
                    )
            ax.axhline(1e3 * target, color="grey", lw=0.8, ls=":")
            ax.set_yscale("symlog", linthresh=1.0)
            if col == 0:
                ax.set_ylabel(ylabel)
            if row_i == len(metrics) - 1:
                ax.set_xlabel(AXIS_LABELS[axis])
    if axes_present:
        grid[0][0].legend(fontsize=7)
    fig.suptitle("Robustness: the paper's filters (dashed) and --robust (solid)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_torque_limits(rows: Sequence[Mapping], path) -> None:
    """The torque-limit case against the payload: closest approach and tool
    error at T (mm), with and without the filter knowing the limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    for group, style in (
        ("torque limits", "-o"),
        ("torque limits, unknown to the filter", "--x"),
    ):
        pts = sorted(
            (r["value"], r["closest_approach_m"], r["final_tool_error_m"])
            for r in _select(rows, group=group, status="ok")
        )
        if not pts:
            continue
        x, closest, error = (np.asarray(c, dtype=float) for c in zip(*pts, strict=True))
        label = "filter knows the limits" if group == "torque limits" else "it does not"
        axes[0].plot(x, 1e3 * closest, style, label=label)
        axes[1].plot(x, 1e3 * error, style, label=label)
    axes[0].axhline(1e3 * TARGETS.min_distance_m, color="grey", lw=0.8, ls=":")
    axes[0].set_ylabel("closest approach (mm)")
    axes[1].set_ylabel("tool error at T (mm)")
    for ax in axes:
        ax.set_xlabel("payload, known (kg)")
    axes[0].legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_study(out: Path, rows: Sequence[Mapping], info: Mapping) -> None:
    """results.csv, the figures, robustness.md and study.json into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.csv").write_text(csv_text(rows))
    plot_mismatch(rows, out / "mismatch.png")
    if _select(rows, group="torque limits"):
        plot_torque_limits(rows, out / "torque_limits.png")
    (out / "robustness.md").write_text(markdown(rows, info.get("wall_time_s")))
    (out / "study.json").write_text(
        json.dumps({**info, "verdicts": verdicts(rows)}, indent=2, default=str) + "\n"
    )


# ---- command line -------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    parser = make_parser("python -m ptsf_drake.tools.robustness", __doc__)
    parser.add_argument(
        "--quick",
        action="store_true",
        help="one or two values per mismatch and a single torque-limit case",
    )
    add_executor_arguments(parser)
    parser.add_argument(
        "--output-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where to write (default: a new out/robustness-* directory)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    closers = []
    with exit_on_error(parser):
        try:
            out = args.output_dir or stamped_dir("robustness")
            if out.exists() and any(out.iterdir()):
                raise PtsfError(f"--output-dir {str(out)!r} already holds files")
            plan = (
                plan_study(axes=QUICK_AXES, torque_limit_payloads_kg=(1.5,))
                if args.quick
                else plan_study()
            )
            executor, kind, workers, closers = open_executor(
                dask=args.dask, executor=args.executor, workers=args.workers
            )
            start = time.perf_counter()
            rows = run_study(plan, executor=executor, progress=not args.quiet)
            wall = time.perf_counter() - start
        finally:
            for close in closers:
                close()
    info = {
        "runs": len(plan.cases),
        "executor": kind,
        "workers": workers,
        "wall_time_s": wall,
        "errors": sum(r["status"] != "ok" for r in rows),
    }
    write_study(out, rows, info)
    print(
        f"{len(plan.cases)} runs on {kind} ({workers} workers) in {wall:.0f} s; "
        f"wrote {out}/robustness.md, results.csv, mismatch.png and study.json"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
