"""A simulated Panda on the bus, in real time, as its driver behaves.

  python -m ptsf_drake.tools.sim_arm [--duration 10] [--lcm-url URL] \\
      [--status-channel PANDA_STATUS] [--command-channel PANDA_COMMAND] \\
      [--expire-s 0.05] [--record arm.npz] \\
      [--command-delay-periods 0] [--drop-status 0] [--drop-command 0] \\
      [--burst FIRST_S:LENGTH_S ...] [--mode torque|velocity]

Every period (1 ms) it publishes ``lcmt_panda_status`` (``PandaStatusSender``'s;
utime: the wall clock at start plus the plant's time, microseconds), applies
the last torque command (``SimArm``: through ``PandaCommandReceiver``, FCI's
gravity compensation added; its watchdog's gravity
compensation and damping after ``--expire-s`` without a fresh command) and
steps the plant, sleeping to keep real time. The fault options act on its
side of the bus: commands applied N periods late, statuses or commands
dropped at random (seeded), all dropped in bursts. At exit it prints one
JSON line: ticks, the watchdog's ticks, overruns (periods it ran late, with
``real_time_factor`` and ``overruns_note`` saying what they mean),
dropped messages and the status-to-command latency (median, p99, max, in
ms: from a status's publication to the arrival of the command answering it,
matched by utime); ``--record`` saves t, q, v, the watchdog flags and the
latencies (npz).
"""

import argparse
import json
import math
import signal
import sys
import time

import numpy as np

from ptsf_drake.bus.commander import PANDA_Q_START
from ptsf_drake.bus.loop import FaultyLink
from ptsf_drake.bus.messages import (
    DecodeTorqueCommand,
    DecodeVelocityCommand,
    MalformedMessageError,
)
from ptsf_drake.bus.node import OpenLcm
from ptsf_drake.bus.panda import PANDA_DRIVER_KD, MakePandaPlant
from ptsf_drake.bus.sim_arm import SimArm
from ptsf_drake.cli import exit_on_error, nonnegative_int, positive_float, probability


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m ptsf_drake.tools.sim_arm", description=__doc__.split("\n")[0]
    )
    p.add_argument(
        "--duration", type=positive_float, default=10.0, help="seconds (default 10)"
    )
    p.add_argument(
        "--period", type=positive_float, default=1e-3, help="s (default 0.001)"
    )
    p.add_argument("--lcm-url", default="", help="default: UDP multicast")
    p.add_argument("--status-channel", default="PANDA_STATUS")
    p.add_argument("--command-channel", default="PANDA_COMMAND")
    p.add_argument(
        "--expire-s",
        type=positive_float,
        default=0.05,
        help="a command older than this engages the watchdog (default 0.05)",
    )
    p.add_argument("--record", default=None, help="save t, q, v, ... here (npz)")
    p.add_argument(
        "--command-delay-periods",
        type=nonnegative_int,
        default=0,
        help="apply each command this many periods late",
    )
    p.add_argument(
        "--drop-status",
        type=probability,
        default=0.0,
        help="drop each status with this probability",
    )
    p.add_argument(
        "--drop-command",
        type=probability,
        default=0.0,
        help="drop each command with this probability",
    )
    p.add_argument(
        "--burst",
        type=_burst,
        action="append",
        default=[],
        metavar="FIRST_S:LENGTH_S",
        help="drop everything from FIRST_S for LENGTH_S (repeatable)",
    )
    p.add_argument("--seed", type=int, default=0, help="of the random drops")
    p.add_argument("--mode", choices=("torque", "velocity"), default="torque")
    return p


def _burst(text: str) -> tuple[float, float]:
    """An argparse type: ``FIRST_S:LENGTH_S``, FIRST_S >= 0, LENGTH_S > 0."""
    try:
        first, length = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not FIRST_S:LENGTH_S (two numbers, e.g. 1.0:0.02)"
        ) from None
    if not (math.isfinite(first) and first >= 0 and math.isfinite(length)):
        raise argparse.ArgumentTypeError(f"{text!r}: FIRST_S must be >= 0")
    if not length > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: LENGTH_S must be > 0")
    return first, length


def _bursts(items, period):
    return [
        (round(first / period), max(1, round(length / period)))
        for first, length in items
    ]


def _stats(latencies_s) -> dict:
    if not len(latencies_s):
        return {"count": 0}
    ms = 1e3 * np.asarray(latencies_s)
    return {
        "count": len(ms),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def overruns_note(overruns: int, ticks: int) -> str:
    """What the summary's ``overruns`` (periods that ended more than a period
    after their deadline) means."""
    if not overruns:
        return "none: every period on time"
    return (
        f"{overruns} of {ticks} periods ended more than a period late: the "
        "simulation ran slower than real time (the machine is busy; once behind, "
        "every later period counts, as the deadlines are the wall clock's). The "
        "arm's physics is the same; its statuses come slower, so the latency "
        "figures read against a slower arm. Not a safety fault; on a quiet "
        "machine expect 0"
    )


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    with exit_on_error(parser):
        lcm = OpenLcm(args.lcm_url)
        utime0 = int(time.time() * 1e6)
        arm = SimArm(
            MakePandaPlant(args.period),
            PANDA_Q_START,
            kd=PANDA_DRIVER_KD,
            expire_s=args.expire_s,
            utime0=utime0,
            mode=args.mode,
        )
    bursts = _bursts(args.burst, args.period)
    status_link = FaultyLink(drop=args.drop_status, bursts=bursts, seed=args.seed)
    command_link = FaultyLink(
        delay_periods=args.command_delay_periods,
        drop=args.drop_command,
        bursts=bursts,
        seed=args.seed + 1,
    )
    received = []
    lcm.Subscribe(args.command_channel, lambda d: received.append(bytes(d)))
    published_at: dict[int, float] = {}
    latencies = []
    t, q, v, wd, age, wall = [], [], [], [], [], []
    overruns = 0
    steps = round(args.duration / args.period)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # as Ctrl-C
    start = time.monotonic()
    try:
        for k in range(steps):
            status = arm.Status()
            status_link.Send(k, status.encode())
            for data in status_link.Due(k):
                lcm.Publish(args.status_channel, data)
                published_at[status.utime] = time.monotonic()
            # Until the period ends: take the commands as they come.
            deadline = start + (k + 1) * args.period
            while True:
                remaining_ms = int((deadline - time.monotonic()) * 1e3)
                lcm.HandleSubscriptions(max(0, min(remaining_ms, 1)))
                if time.monotonic() >= deadline - 2e-4:
                    break
            now = time.monotonic()
            for data in received:
                try:
                    decode = (
                        DecodeVelocityCommand
                        if args.mode == "velocity"
                        else DecodeTorqueCommand
                    )
                    utime, _ = decode(data, arm.n)
                except MalformedMessageError:
                    utime = None
                sent = published_at.pop(utime, None)
                if sent is not None:
                    latencies.append(now - sent)
                command_link.Send(k, data)
            received.clear()
            for data in command_link.Due(k):
                arm.OnCommand(data)
            if len(published_at) > 1000:
                for key in sorted(published_at)[:-1000]:
                    del published_at[key]
            arm.Step()
            t.append(arm.context.get_time())
            q.append(arm.q)
            v.append(arm.v)
            wd.append(arm.last_watchdog)
            a = arm.last_command_age_us
            age.append(-1 if a is None else a)
            wall.append(time.monotonic() - start)
            if time.monotonic() > deadline + args.period:
                overruns += 1
    except KeyboardInterrupt:
        pass
    wall_s = time.monotonic() - start
    summary = dict(
        ticks=len(t),
        wall_s=wall_s,
        watchdog_ticks=arm.watchdog_ticks,
        commanded_ticks=arm.commanded_ticks,
        malformed_commands=arm.malformed,
        overruns=overruns,
        real_time_factor=(t[-1] - t[0]) / wall_s if len(t) > 1 else None,
        overruns_note=overruns_note(overruns, len(t)),
        dropped_status=status_link.dropped,
        dropped_command=command_link.dropped,
        latency=_stats(latencies),
    )
    if args.record:
        np.savez(
            args.record,
            t=np.array(t),
            q=np.array(q),
            v=np.array(v),
            watchdog=np.array(wd),
            latency_s=np.array(latencies),
            command_age_us=np.array(age),
            wall_s=np.array(wall),
        )
    print(json.dumps({"summary": summary}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
