"""What a run of the study writes: output directories, summary, log and replay.

Every file goes into a temporary sibling directory first and is moved into
place when all are written, so an interrupted run never leaves half a result
and an existing result is never silently overwritten.
"""

import csv
import io
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ptsf_drake.baxter.diagram import StudyDiagram
from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import SimulationLog, simulate
from ptsf_drake.baxter.visualization import write_replay
from ptsf_drake.errors import PtsfError


def stamped_dir(prefix: str, root: Path = Path("out")) -> Path:
    """A new directory name ``root/prefix-YYYYmmdd-HHMMSS[-i]``."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{prefix}-{stamp}"
    candidate, i = base, 1
    while candidate.exists():
        i += 1
        candidate = Path(f"{base}-{i}")
    return candidate


def default_output_dir(scenario: Scenario, root: Path = Path("out")) -> Path:
    return stamped_dir(scenario.filter, root)


def check_output_dir(path: Path, overwrite: bool) -> None:
    if path.exists() and not path.is_dir():
        raise PtsfError(f"--output-dir {str(path)!r} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise PtsfError(
            f"--output-dir {str(path)!r} already holds files; pass --overwrite "
            "to replace them, or choose another directory"
        )


def write_outputs(path: Path, files: dict, overwrite: bool) -> None:
    """Writes every file into a temporary sibling, then moves it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp's 0700 would outlive the rename
    try:
        for name, writer in files.items():
            writer(tmp / name)
        if path.exists():
            if not overwrite and any(path.iterdir()):
                raise PtsfError(f"{str(path)!r} appeared while running; not replaced")
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def format_summary(summary: dict) -> str:
    """A short human-readable table of one run."""

    def mm(x):
        return "n/a" if x is None else f"{x * 1e3:8.2f} mm"

    act = summary["activation_time_s"]
    rows = [
        ("filter", summary["filter"]),
        *([("command", summary["command"])] if "command" in summary else []),
        ("min distance to sphere", mm(summary["min_sphere_distance_m"])),
        ("min table gap", mm(summary["min_table_gap_m"])),
        ("table gap at T", mm(summary["final_table_gap_m"])),
        ("tool error at T", mm(summary["final_tool_error_m"])),
        (
            "max joint error at T",
            f"{max(abs(e) for e in summary['final_joint_error_deg']):8.3f} deg",
        ),
        ("activation time", "never" if act is None else f"{act:8.3f} s"),
        ("safety margin", mm(summary["safety_margin_m"])),
        ("QP failures", f"{summary['qp_failures']:8d}"),
        *_real_arm_rows(summary),
        (
            "min sigma_min(J)",
            # Assumption 1's sigma_min is the filter's; with no filter the log
            # holds zeros, not a measure.
            "n/a"
            if summary["filter"] == "none"
            else _optional(summary["min_sigma_min_J"], "8.4f"),
        ),
        ("wall time", f"{summary['wall_time_s']:8.2f} s"),
    ]
    if summary["filter_tick_median_us"] is not None:
        rows.append(
            ("filter tick (median)", f"{summary['filter_tick_median_us']:8.1f} us")
        )
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _real_arm_rows(summary: dict) -> list[tuple[str, str]]:
    """The relaxation's and the torque limits' figures, for runs that use
    them (``robust``, ``torque_limits``) or relaxed a tick."""
    sc = summary.get("scenario", {})
    if not (
        sc.get("robust") or sc.get("torque_limits") or summary.get("qp_relaxed_ticks")
    ):
        return []
    return [
        ("QP relaxed ticks", f"{summary['qp_relaxed_ticks']:8d}"),
        ("max row violation", f"{summary['max_violation_rad_s2']:8.3f} rad/s^2"),
        ("torque-limit ticks", f"{summary['torque_limit_ticks']:8d}"),
    ]


def _optional(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def run_one(
    scenario: Scenario,
    *,
    quiet: bool = False,
    study: StudyDiagram | None = None,
    jerk: bool = True,
):
    """Simulates one scenario with a progress bar; returns (log, summary).

    ``study``: a diagram of the scenario's structure to run it on (see
    ``simulate``); ``jerk``: as in ``summarize``.
    """
    log = simulate_with_progress(simulate, scenario, quiet=quiet, study=study)
    return log, summarize(log, jerk=jerk)


def simulate_with_progress(run, scenario: Scenario, *, quiet: bool = False, **options):
    """``run(scenario, **options)`` (``simulate`` or ``simulate_velocity``)
    with a progress bar of simulated seconds on stderr, unless ``quiet``."""
    if quiet:
        return run(scenario, **options)
    with tqdm(
        total=scenario.sim_duration_s,
        unit="s",
        desc=f"{scenario.filter:>4}",
        bar_format="{desc} {bar} {n:.2f}/{total:.2f} s sim [{elapsed}]",
        file=sys.stderr,
        leave=False,
    ) as bar:
        return run(scenario, progress=lambda t: bar.update(t - bar.n), **options)


def save_run(
    path: Path, log, summary: dict, overwrite: bool, replay_html: str | None = None
) -> None:
    """Writes summary.json, log.npz and replay.html (``replay_html`` if given,
    else a fresh recording of ``log``)."""

    def replay(p: Path) -> None:
        if replay_html is not None:
            p.write_text(replay_html, encoding="utf-8")
            return
        try:
            write_replay(log, p)
        except RuntimeError as e:  # e.g. Meshcat cannot open a local socket
            print(f"warning: replay.html not written: {e}", file=sys.stderr)

    write_outputs(
        path,
        {
            "summary.json": lambda p: p.write_text(
                json.dumps(summary, indent=2) + "\n"
            ),
            "log.npz": lambda p: np.savez_compressed(p, **log.arrays()),
            "replay.html": replay,
        },
        overwrite,
    )


def write_run(directory: Path, log: SimulationLog, summary: Mapping) -> None:
    """``summary.json`` and ``log.npz`` of one run into a new ``directory``."""
    directory.mkdir(parents=True)
    (directory / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez_compressed(directory / "log.npz", **log.arrays())


def csv_text(rows: Sequence[Mapping]) -> str:
    """Rows as CSV: the columns of every row in first-seen order, None empty."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return buffer.getvalue()


def read_csv(path: str | Path) -> list[dict]:
    """The rows of :func:`csv_text`, numbers parsed back (empty -> None)."""

    def parse(text: str):
        if text == "":
            return None
        try:
            return float(text)
        except ValueError:
            return text

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in row.items()} for row in csv.DictReader(f)]
