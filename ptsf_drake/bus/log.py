"""The guard's tick log: one JSON line a tick, readable after a crash.

The first line is a header (``{"header": {...}}``: the config's file, the
rows' names, the period); then one record per tick (``GuardCore``'s: wall
time, status utime, filter time, mode, q, v, nominal and safe torque, the
published command, h of every row, which rows bind (``active``), the
commanded acceleration nu, the QP
status, the faults, the latency)
and a last ``{"summary": {...}}`` line on a clean exit. Lines are written
through a buffer flushed every ``flush_ticks`` records and on close, so a
crash or Ctrl-C loses at most the unflushed ticks, and a torn last line is
skipped by :func:`ReadTickLog`.
"""

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ptsf_drake.errors import ConfigurationError


def _clean(value):
    """NaN and inf as None (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_clean(x) for x in value]
    if isinstance(value, dict):
        return {k: _clean(x) for k, x in value.items()}
    return value


def _dumps(value) -> str:
    """JSON of ``value``; NaN and inf as None (the scan only when present)."""
    try:
        return json.dumps(value, allow_nan=False)
    except ValueError:
        return json.dumps(_clean(value))


class TickLog:
    """Appends ticks to ``path`` (module docstring)."""

    def __init__(self, path, header: dict, *, flush_ticks: int = 100):
        self.path = Path(path)
        self._file = self.path.open("w", encoding="utf-8")
        self._flush_ticks = int(flush_ticks)
        self._pending = 0
        self._file.write(json.dumps({"header": _clean(header)}) + "\n")
        self._file.flush()

    def Write(self, record: dict) -> None:
        self._file.write(_dumps(record) + "\n")
        self._pending += 1
        if self._pending >= self._flush_ticks:
            self.Flush()

    def Flush(self) -> None:
        self._file.flush()
        self._pending = 0

    def Close(self, summary: dict | None = None) -> None:
        if self._file.closed:
            return
        if summary is not None:
            self._file.write(json.dumps({"summary": _clean(summary)}) + "\n")
        self._file.close()


class MemoryLog:
    """A log kept in memory (``records``), for tests and in-process runs."""

    def __init__(self):
        self.records: list[dict] = []

    def Write(self, record: dict) -> None:
        self.records.append(record)

    def Flush(self) -> None:
        pass

    def Close(self, summary=None) -> None:
        pass


@dataclass
class GuardLogData:
    """What :func:`ReadTickLog` read."""

    header: dict
    records: list[dict]
    summary: dict | None = None
    torn_lines: int = 0
    extra: dict = field(default_factory=dict)

    def Array(self, key: str, modes=None) -> np.ndarray:
        """``key`` (q, v, nominal, safe, command, h) of the records that have
        it (of ``modes`` if given), one row each."""
        rows = [
            r[key]
            for r in self.records
            if r.get(key) is not None and (modes is None or r["mode"] in modes)
        ]
        return np.array(rows, dtype=float)

    def Times(self, key: str = "q", modes=None) -> np.ndarray:
        return np.array(
            [
                r["t"]
                for r in self.records
                if r.get(key) is not None and (modes is None or r["mode"] in modes)
            ],
            dtype=float,
        )


def ReadTickLog(path) -> GuardLogData:
    """The log at ``path``; lines that do not parse (a torn last line after a
    crash) are counted, not raised."""
    path = Path(path)
    if not path.is_file():
        raise ConfigurationError(f"guard log {str(path)!r} does not exist")
    header, records, summary, torn = None, [], None, 0
    with path.open(encoding="utf-8") as f:
        for line in f:
            try:
                item = json.loads(line)
            except json.JSONDecodeError:
                torn += 1
                continue
            if "header" in item:
                header = item["header"]
            elif "summary" in item:
                summary = item["summary"]
            else:
                records.append(item)
    if header is None:
        raise ConfigurationError(f"guard log {str(path)!r} has no header line")
    return GuardLogData(header, records, summary, torn)
