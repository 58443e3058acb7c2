"""The guard process: the safety filter between a commander and the driver.

  python -m ptsf_drake.tools.guard --config models/panda_guard.yaml \\
      [--log guard.jsonl] [--duration 10] [--lcm-url URL]

It subscribes to the status and nominal channels of the config
(``GuardConfig``, ptsf_drake/bus/config.py), runs the filter once per status
(``GuardCore``) and publishes the safe command on the driver's channel, in a
``HandleSubscriptions(1 ms)`` loop; the faults' answers are in
ptsf_drake/bus/guard.py and docs/hardware.md. Every tick goes to the log
(JSON lines, flushed every ``log_flush_ticks``); on Ctrl-C, SIGTERM or
``--duration`` it writes the summary (counts: ticks, holds, malformed, stale,
missed deadlines) to the log and to stdout as one JSON line.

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
        core = MakeGuardCore(config)
        url = config.lcm_url if args.lcm_url is None else args.lcm_url
        lcm = OpenLcm(url)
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
        )
        log = TickLog(log_path, header, flush_ticks=config.log_flush_ticks)
    ch = config.channels
    node = GuardNode(
        core,
        lcm,
        status_channel=ch.status,
        nominal_channel=ch.nominal,
        command_channel=ch.command,
        log=log,
    )
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # as Ctrl-C
    first_few = _FirstFew()
    logging.getLogger("ptsf_drake.bus").addFilter(first_few)
    print(
        json.dumps({"ready": True, "status": ch.status, "command": ch.command}),
        flush=True,
    )
    end = time.monotonic() + args.duration if args.duration else float("inf")
    try:
        while time.monotonic() < end:
            node.Spin(1)
    except KeyboardInterrupt:
        pass
    finally:
        summary = core.Summary()
        summary["published"] = node.published
        summary["stale_status_note"] = stale_status_note(
            core.counters.stale_status_events, core.period_s
        )
        if log is not None:
            log.Close(summary)
        print(json.dumps({"summary": summary}), flush=True)
        logging.getLogger("ptsf_drake.bus").removeFilter(first_few)
    return 0


if __name__ == "__main__":
    sys.exit(main())
