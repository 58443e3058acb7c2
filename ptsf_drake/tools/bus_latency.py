"""The three processes on the default LCM URL, timed, under each bus fault.

  python -m ptsf_drake.tools.bus_latency [--duration 5] [--cases all] \\
      [--config models/panda_guard.yaml] [--out docs/bus_latency.csv] \\
      [--commander-gains inertia|pd] [--mode torque|velocity]

Per case it starts the guard, the commander and ``sim_arm`` (with the case's
fault options: commands 1, 2, 5 periods late; 1 % and 10 % of statuses and
commands dropped; 20 and 100 ms bursts), lets the arm run ``--duration``
seconds in real time, stops them (SIGTERM) and reports: the status-to-command
latency the arm saw (median, p99, max; matched by utime), the share of
statuses the guard computed, its missed deadlines and skipped statuses, the
arm's watchdog ticks and overruns, the age of the command the arm applied
(its clock minus the command's utime: how old the state behind the torque
is; median, p99), the arm's top joint speed, and the least h of every row along the
arm's recorded motion (h < 0: violated). ``--mode velocity`` runs all three
in velocity mode (the arm's velocity servo).
"""

import argparse
import csv
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ptsf_drake.bus.config import LoadGuardConfig, MakeGuardCore

_ROOT = Path(__file__).resolve().parents[2]

CASES = {
    "no fault": [],
    "command 1 period late": ["--command-delay-periods", "1"],
    "command 2 periods late": ["--command-delay-periods", "2"],
    "command 5 periods late": ["--command-delay-periods", "5"],
    "1 % dropped": ["--drop-status", "0.01", "--drop-command", "0.01"],
    "10 % dropped": ["--drop-status", "0.1", "--drop-command", "0.1"],
    "20 ms burst at 1 s": ["--burst", "1.0:0.02"],
    "100 ms burst at 1 s": ["--burst", "1.0:0.1"],
}


def _last_json(path):
    lines = [x for x in Path(path).read_text().splitlines() if x.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


def RunCase(
    config_path,
    sim_args,
    duration_s,
    folder: Path,
    gains: str = "inertia",
    mode: str = "torque",
) -> dict:
    """One case (module docstring): the summaries of the guard and the arm."""
    py = [sys.executable, "-m"]

    def start(name, *args):
        return subprocess.Popen(
            [*py, f"ptsf_drake.tools.{name}", *args],
            cwd=_ROOT,
            stdout=(folder / f"{name}.out").open("w"),
            stderr=(folder / f"{name}.err").open("w"),
        )

    guard = start(
        "guard",
        "--config",
        str(config_path),
        "--log",
        str(folder / "guard.jsonl"),
        "--mode",
        mode,
    )
    commander = start(
        "commander", "--duration", "600", "--gains", gains, "--mode", mode
    )
    ready = lambda n: '"ready"' in (folder / f"{n}.out").read_text()  # noqa: E731
    end = time.monotonic() + 60
    while not (ready("guard") and ready("commander")) and time.monotonic() < end:
        time.sleep(0.1)
    arm = start(
        "sim_arm",
        "--duration",
        str(duration_s),
        "--record",
        str(folder / "arm.npz"),
        "--mode",
        mode,
        *sim_args,
    )
    arm.wait()
    for p in (guard, commander):
        p.send_signal(signal.SIGTERM)
        p.wait(30)
    return dict(
        arm=_last_json(folder / "sim_arm.out").get("summary", {}),
        guard=_last_json(folder / "guard.out").get("summary", {}),
        record=np.load(folder / "arm.npz"),
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ptsf_drake.tools.bus_latency")
    p.add_argument("--config", default=str(_ROOT / "models" / "panda_guard.yaml"))
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--cases", default="all", help="'all' or names joined by ','")
    p.add_argument("--out", default=None)
    p.add_argument("--keep", default=None, help="a folder: keep each case's files")
    p.add_argument("--commander-gains", choices=("inertia", "pd"), default="inertia")
    p.add_argument("--mode", choices=("torque", "velocity"), default="torque")
    args = p.parse_args(argv)
    names = list(CASES) if args.cases == "all" else args.cases.split(",")
    config = LoadGuardConfig(args.config)
    config.mode = "torque"  # h of the rows along the motion, either mode
    engine = MakeGuardCore(config).engine
    rows_of = engine.BindRows()
    header = (
        "case",
        "latency_median_ms",
        "latency_p99_ms",
        "latency_max_ms",
        "computed_share",
        "missed_deadlines",
        "skipped_status",
        "stale_status_events",
        "arm_watchdog_ticks",
        "arm_overruns",
        "age_median_ms",
        "age_p99_ms",
        "max_speed_rad_s",
        "min_h",
        "worst_row",
        "safe",
    )
    print(" | ".join(header), flush=True)
    table = []
    for k, name in enumerate(names, 1):
        print(f"[{k}/{len(names)}] {name} ...", file=sys.stderr, flush=True)
        if args.keep:
            folder = Path(args.keep) / name.replace(" ", "_").replace("%", "pc")
            folder.mkdir(parents=True, exist_ok=True)
            out = RunCase(
                args.config,
                CASES[name],
                args.duration,
                folder,
                args.commander_gains,
                args.mode,
            )
        else:
            with tempfile.TemporaryDirectory() as tmp:
                out = RunCase(
                    args.config,
                    CASES[name],
                    args.duration,
                    Path(tmp),
                    args.commander_gains,
                    args.mode,
                )
        arm, guard, rec = out["arm"], out["guard"], out["record"]
        lat = arm.get("latency", {})
        # The applied command's age on the arm's clock (ms; watchdog ticks out).
        age = rec["command_age_us"][rec["command_age_us"] >= 0] * 1e-3
        h = np.array(
            [engine.CalcRows(0.0, q, np.zeros(7), rows_of)[2] for q in rec["q"][::5]]
        )
        row = (
            name,
            f"{lat.get('median_ms', np.nan):.2f}",
            f"{lat.get('p99_ms', np.nan):.2f}",
            f"{lat.get('max_ms', np.nan):.2f}",
            f"{guard.get('ticks', 0) / max(arm.get('ticks', 1), 1):.2f}",
            guard.get("missed_deadlines"),
            guard.get("skipped_status"),
            guard.get("stale_status_events"),
            arm.get("watchdog_ticks"),
            arm.get("overruns"),
            f"{np.median(age):.1f}" if len(age) else "",
            f"{np.percentile(age, 99):.1f}" if len(age) else "",
            f"{np.abs(rec['v']).max():.2f}",
            f"{h.min():.2e}",
            engine.barriers[int(np.argmin(h.min(axis=0)))].label,
            "yes" if h.min() >= -1e-4 else "NO",
        )
        table.append(row)
        print(" | ".join(str(x) for x in row), flush=True)
    if args.out:
        with open(args.out, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
