"""The guard process: the safety filter between a commander and the driver.

  python -m ptsf_drake.tools.guard --config models/panda_guard.yaml \\
      [--log guard.jsonl] [--duration 10] [--lcm-url URL] \\
      [--status-channel C] [--nominal-channel C] [--command-channel C]

It subscribes to the status and nominal channels of the config
(``GuardConfig``, ptsf_drake/bus/config.py), runs the filter once per status
(``GuardCore``) and publishes the safe command on the driver's channel, in a
loop that waits at most 1 ms for a message (on a UDP multicast URL the
status and nominal channels are read from the guard's own socket,
``UdpmReader``: the newest status); the faults' answers are in
ptsf_drake/bus/guard.py and docs/hardware.md. Every tick goes to the log
(JSON lines, flushed every ``log_flush_ticks``); on Ctrl-C, SIGTERM or
``--duration`` it finishes the tick under way (a command published is
always in the log: the signals only ask the loop to stop), then writes the
summary (counts: ticks, holds, malformed by kind, stale, missed deadlines,
foreign commands) to the log and to stdout as one JSON line. The URL and
the channels on the command line override the YAML's.

A fault's line (status stale, status back, nominal stale, nominal back) is
printed the first ``SHOWN`` times of its kind; later ones are counted, not
printed, and the summary's ``stale_status_note`` says how many there were
and what they mean: on a loaded machine the statuses arrive late in
stretches (the arm's process falls behind its period), the guard stops
publishing and the driver's command expiry holds the arm, each time.
"""

import argparse
import collections
import json
import logging
import signal
import sys
import time

from ptsf_drake.bus.config import LoadGuardConfig, MakeGuardCore
from ptsf_drake.bus.log import TickLog
from ptsf_drake.bus.node import GuardNode, OpenLcm
from ptsf_drake.bus.udpm import UdpmAddress, UdpmReader
from ptsf_drake.cli import positive_float
from ptsf_drake.errors import PtsfError

SHOWN = 3
"""Lines printed per kind of fault; the rest are counted (module docstring)."""


class _FirstFew(logging.Filter):
    """Passes the first ``SHOWN`` records of each kind (the message's first
    two words), marks the last one shown, drops the rest."""

    def __init__(self):
        super().__init__()
        self.counts = collections.Counter()

    def filter(self, record: logging.LogRecord) -> bool:
        kind = " ".join(record.getMessage().split()[:2])
        self.counts[kind] += 1
        if self.counts[kind] == SHOWN:
            record.msg = f"{record.getMessage()} (further '{kind}' lines not printed)"
            record.args = ()
        return self.counts[kind] <= SHOWN


def stale_status_note(events: int, period_s: float) -> str:
    """What the summary's ``stale_status_events`` means."""
    if not events:
        return "none: a status arrived every period"
    return (
        f"{events} stretch(es) with no status for longer than the stale window "
        f"(a few periods of {period_s * 1e3:g} ms): the arm's process fell behind "
        "(a busy machine does this), the guard published nothing and the "
        "driver's command expiry held the arm; each resumed on the next status. "
        "Not a safety fault; alarming on a quiet machine or a real arm, where "
        "statuses must not stop"
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m ptsf_drake.tools.guard", description=__doc__.split("\n")[0]
    )
    p.add_argument("--config", required=True, help="the guard's YAML (GuardConfig)")
    p.add_argument("--log", default=None, help="the tick log (default: log_file)")
    p.add_argument(
        "--duration", type=positive_float, default=None, help="seconds, then exit"
    )
    p.add_argument("--lcm-url", default=None, help="overrides lcm_url")
    for name in ("status", "nominal", "command"):
        p.add_argument(
            f"--{name}-channel", default=None, help=f"overrides channels.{name}"
        )
    p.add_argument(
        "--mode", choices=("torque", "velocity"), default=None, help="overrides mode"
    )
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        config = LoadGuardConfig(args.config)
        if args.mode is not None:
            config.mode = args.mode
        for name in ("status", "nominal", "command"):
            value = getattr(args, f"{name}_channel")
            if value is not None:
                if not value:
                    raise PtsfError(f"--{name}-channel={value!r} must not be empty")
                setattr(config.channels, name, value)
        if args.lcm_url is not None:
            config.lcm_url = args.lcm_url
        core = MakeGuardCore(config)
        lcm = OpenLcm(config.lcm_url)
        udpm = UdpmAddress(config.lcm_url) is not None
    except PtsfError as e:
        print(f"guard: {e}", file=sys.stderr)
        return 2
    log_path = args.log if args.log is not None else config.log_file
    log = None
    if log_path:
        header = dict(
            config=str(args.config),
            robot=config.robot,
            period_s=core.period_s,
            rows=[
                getattr(b, "label", None) or getattr(b, "name", str(i))
                for i, b in enumerate(core.engine.barriers)
            ],
            channels=vars(config.channels),
            lcm_url=config.lcm_url,
            clocks=dict(  # received_s is on the monotonic clock
                monotonic_s=time.monotonic(), wall_s=time.time()
            ),
        )
        log = TickLog(log_path, header, flush_ticks=config.log_flush_ticks)
    ch = config.channels
    reader = None
    if udpm:  # the newest status (ptsf_drake/bus/node.py)
        channels = [ch.status, ch.nominal, ch.command]
        reader = UdpmReader(config.lcm_url, channels, clock=core.clock)
    node = GuardNode(
        core,
        lcm,
        status_channel=ch.status,
        nominal_channel=ch.nominal,
        command_channel=ch.command,
        log=log,
        reader=reader,
    )
    first_few = _FirstFew()
    logging.getLogger("ptsf_drake.bus").addFilter(first_few)
    with StopOnSignals() as stop:
        print(
            json.dumps({"ready": True, "status": ch.status, "command": ch.command}),
            flush=True,
        )
        summary = Serve(node, log, args.duration, stop)
    logging.getLogger("ptsf_drake.bus").removeFilter(first_few)
    print(json.dumps({"summary": summary}), flush=True)
    return 0


class StopOnSignals:
    """Within ``with``, SIGTERM and SIGINT set ``requested`` (truthy) instead
    of raising: the loop stops between ticks, never between a publish and
    its log line. The handlers before are restored on exit."""

    _SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.requested = 0
        self._saved = {}

    def __enter__(self):
        for sig in self._SIGNALS:
            self._saved[sig] = signal.signal(sig, self._On)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)

    def _On(self, signum, frame) -> None:
        self.requested = signum

    def __bool__(self) -> bool:
        return bool(self.requested)


def Serve(node: GuardNode, log, duration_s, stop) -> dict:
    """Spins ``node`` until ``stop`` (or ``duration_s``), then closes the log
    with the summary and returns it."""
    end = time.monotonic() + duration_s if duration_s else float("inf")
    try:
        while not stop and time.monotonic() < end:
            node.Spin(1)
    finally:
        summary = node.core.Summary()
        summary["published"] = node.published
        summary["stale_status_note"] = stale_status_note(
            node.core.counters.stale_status_events, node.core.period_s
        )
        if log is not None:
            log.Close(summary)
    return summary


if __name__ == "__main__":
    sys.exit(main())
