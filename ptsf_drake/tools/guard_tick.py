"""The guard's tick in one process: ``GuardCore.OnStatus`` and the log line.

The demo's sweep in lockstep on ``memq://`` (``ptsf_drake.bus.loop``, as
``bus_study``'s no-fault case: models/panda_guard.yaml, its 20 rows), each
``OnStatus`` (decode the status, the filter, encode the command) timed in
wall and thread CPU time, then every tick's record written by ``TickLog``
to a file and timed. Per mode: the median, p90, p99 and max over every tick
of every repeat, and the spread of the per-repeat medians. What a tick costs
without a process boundary or a scheduler (the three-process latency is
``bus_latency``'s).

Examples:

  python -m ptsf_drake.tools.bench --guard
  python -m ptsf_drake.tools.guard_tick --modes torque,velocity --repeats 3
"""

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ptsf_drake.bus.config import LoadGuardConfig
from ptsf_drake.bus.log import TickLog
from ptsf_drake.bus.loop import RunInProcess
from ptsf_drake.cli import make_parser, positive_int, write_json
from ptsf_drake.tools.bus_study import MakeSweep

_ROOT = Path(__file__).resolve().parents[2]


def _stats(ms: np.ndarray) -> dict:
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def MeasureMode(config, mode: str, duration_s: float) -> dict:
    """One repeat in ``mode``: the ticks' wall and CPU times (ms), the log's."""
    arm, commander, core = MakeSweep(dataclasses.replace(config, mode=mode))
    wall, cpu = [], []
    on_status = core.OnStatus

    def timed(data, received_s):
        w, c = time.perf_counter(), time.thread_time()
        tick = on_status(data, received_s)
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
        return tick

    core.OnStatus = timed
    result = RunInProcess(arm, commander, core, duration_s)
    log_s = []
    with tempfile.TemporaryDirectory() as tmp:
        log = TickLog(Path(tmp) / "guard.jsonl", {"rows": []})
        for record in result.records:
            w = time.perf_counter()
            log.Write(record)
            log_s.append(time.perf_counter() - w)
        log.Close()
    return {
        "wall_ms": 1e3 * np.array(wall),
        "cpu_ms": 1e3 * np.array(cpu),
        "log_ms": 1e3 * np.array(log_s),
        "rows": core.engine.num_rows,
    }


def Measure(config_path, modes, repeats: int, duration_s: float) -> dict:
    """Every mode, the repeats alternated mode by mode (module docstring)."""
    config = LoadGuardConfig(config_path)
    runs = {m: [] for m in modes}
    for _ in range(repeats):
        for m in modes:
            runs[m].append(MeasureMode(config, m, duration_s))
    out = {}
    for m, rs in runs.items():
        out[m] = {"rows": rs[0]["rows"], "ticks": sum(len(r["wall_ms"]) for r in rs)}
        for key in ("wall_ms", "cpu_ms", "log_ms"):
            out[m][key[:-3]] = _stats(np.concatenate([r[key] for r in rs]))
            medians = [float(np.median(r[key])) for r in rs]
            out[m][key[:-3]]["repeat_medians_ms"] = [min(medians), max(medians)]
    return out


def main(argv=None) -> int:
    p = make_parser("python -m ptsf_drake.tools.guard_tick", __doc__)
    p.add_argument("--config", default=str(_ROOT / "models" / "panda_guard.yaml"))
    p.add_argument("--modes", default="torque,velocity")
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--duration", type=float, default=2.0, help="simulated s")
    p.add_argument("--json", metavar="FILE", default=None)
    args = p.parse_args(argv)
    modes = args.modes.split(",")
    bad = [m for m in modes if m not in ("torque", "velocity")]
    if bad:
        p.error(f"--modes {args.modes!r}: {bad} not 'torque' or 'velocity'")
    if not args.duration > 0:
        p.error(f"--duration {args.duration} must be > 0")
    res = Measure(args.config, modes, args.repeats, args.duration)
    for m, r in res.items():
        n = f"{r['rows']} rows, {r['ticks']} ticks ({args.repeats} repeats)"
        print(f"{m} mode, {n}")
        for key, what in (
            ("wall", "OnStatus wall"),
            ("cpu", "OnStatus CPU"),
            ("log", "log line"),
        ):
            s = r[key]
            lo, hi = s["repeat_medians_ms"]
            print(
                f"  {what:14s} median {s['median_ms']:.3f} ms (repeats {lo:.3f}-"
                f"{hi:.3f}), p90 {s['p90_ms']:.3f}, p99 {s['p99_ms']:.3f}, "
                f"max {s['max_ms']:.2f}"
            )
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
