"""How often the guard process computes a status that already had a newer one.

  python -m ptsf_drake.tools.bus_newest [--duration 3] [--runs 1] \\
      [--config YAML] [--port 7695] [--root DIR]

Starts the guard process (``ptsf_drake.tools.guard``, from ``--root``: a
checkout, default this one) on its own multicast port, publishes a status
and a zero nominal every millisecond for ``--duration`` seconds (utime: this
process's CLOCK_MONOTONIC at sending, in microseconds; busy-waited), stops
the guard with SIGTERM and reads its log. A computed status is stale when
this process had sent a newer one before the guard received it (the log's
``received_s``, or ``wall_s`` in an older log, is CLOCK_MONOTONIC too).
Prints per run one JSON line: statuses sent and computed, the stale
fraction, the receipt lag (median, p99, microseconds), and the commands
received here that are not in the guard's log (a signal landing between a
publish and its log line).
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from drake import lcmt_panda_command
from pydrake.lcm import DrakeLcm

from ptsf_drake.bus.messages import StatusMessage, TorqueCommand
from ptsf_drake.cli import positive_float

_ROOT = Path(__file__).resolve().parents[2]
_Q = np.array([-2.3, 0.0, 0.0, -1.5, 0.0, 1.6, 0.8])  # every row far off


def RunOnce(root: Path, config: str, port: int, duration_s: float, folder: Path):
    """One run (module docstring): its figures as a dict."""
    url = f"udpm://239.255.76.67:{port}?ttl=0"
    env = dict(os.environ, PYTHONPATH=str(root))
    log = str(folder / "guard.jsonl")
    command = [sys.executable, "-m", "ptsf_drake.tools.guard", "--config", config]
    command += ["--log", log, "--lcm-url", url]
    with (folder / "guard.out").open("w") as out, (folder / "guard.err").open("w") as e:
        guard = subprocess.Popen(
            command,
            cwd=root,
            env=env,
            stdout=out,
            stderr=e,
        )
    end = time.monotonic() + 120
    while '"ready"' not in (folder / "guard.out").read_text():
        if guard.poll() is not None or time.monotonic() > end:
            raise RuntimeError(f"the guard did not start: {folder / 'guard.err'}")
        time.sleep(0.05)
    lcm = DrakeLcm(url)
    commands = []
    lcm.Subscribe("PANDA_COMMAND", lambda d: commands.append(bytes(d)))
    sends, zero = [], np.zeros(7)
    start, k = time.monotonic(), 0
    while (now := time.monotonic()) - start <= duration_s:
        if now < start + k * 1e-3:
            continue
        utime = int(now * 1e6)
        lcm.Publish("PANDA_COMMAND_NOMINAL", TorqueCommand(utime, zero).encode())
        lcm.Publish("PANDA_STATUS", StatusMessage(utime, _Q, zero).encode())
        sends.append(utime)
        k += 1
        lcm.HandleSubscriptions(0)
    guard.send_signal(signal.SIGTERM)
    while guard.poll() is None:
        lcm.HandleSubscriptions(5)
    for _ in range(20):
        lcm.HandleSubscriptions(5)
    lines = (folder / "guard.jsonl").read_text().splitlines()[1:]
    records = [json.loads(x) for x in lines]
    records = [r for r in records if r.get("mode") in ("filter", "hold")]
    key = "received_s" if records and "received_s" in records[0] else "wall_s"
    logged = {r.get("command_utime", r["utime"]) for r in records}
    received = [lcmt_panda_command.decode(d).utime for d in commands]
    sends = np.array(sends)
    stale, lag = 0, []
    for r in records:
        i = np.searchsorted(sends, r["utime"], side="right")
        stale += bool(i < len(sends) and sends[i] <= r[key] * 1e6)
        lag.append(r[key] * 1e6 - r["utime"])
    return dict(
        sent=len(sends),
        computed=len(records),
        stale_fraction=stale / max(len(records), 1),
        lag_median_us=float(np.median(lag)) if lag else None,
        lag_p99_us=float(np.percentile(lag, 99)) if lag else None,
        commands_received=len(received),
        commands_missing_from_log=sum(u not in logged for u in received),
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m ptsf_drake.tools.bus_newest",
        description=__doc__.split("\n")[0],
    )
    p.add_argument("--duration", type=positive_float, default=3.0)
    p.add_argument("--runs", type=int, default=1)
    p.add_argument(
        "--config", default=None, help="default: the root's models/panda_guard.yaml"
    )
    p.add_argument("--port", type=int, default=7695, help="the multicast port")
    p.add_argument("--root", default=str(_ROOT), help="the checkout to run")
    args = p.parse_args(argv)
    if args.runs < 1 or not 1024 <= args.port <= 65535:
        p.error(f"--runs={args.runs} must be >= 1, --port={args.port} in 1024-65535")
    config = args.config or str(Path(args.root) / "models" / "panda_guard.yaml")
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            figures = RunOnce(
                Path(args.root), config, args.port, args.duration, Path(tmp)
            )
        print(json.dumps(figures), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
