"""The three nodes in one process on one LCM (``memq://``), in lockstep.

:func:`RunInProcess` runs the simulated arm, the commander and the guard
through the bus messages (encoded and decoded as between processes), one
period at a time, on the arm's clock (the guard's clock is the arm's time:
no wall clock, no deadline misses). Per period: the arm publishes its status
(through ``status_link``), the commander answers with its nominal, the guard
with its command (through ``command_link``), the arm steps. A
:class:`FaultyLink` delays or drops a channel's messages, for the fault
tests and the study.
"""

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pydrake.lcm import DrakeLcm

from ptsf_drake.bus.commander import WaypointCommander
from ptsf_drake.bus.guard import GuardCore
from ptsf_drake.bus.log import MemoryLog
from ptsf_drake.bus.node import GuardNode
from ptsf_drake.bus.sim_arm import SimArm
from ptsf_drake.errors import ConfigurationError


class FaultyLink:
    """A channel's messages delayed by ``delay_periods`` and dropped with
    probability ``drop`` (independent, seeded), or in ``bursts`` (a list of
    ``(first_period, periods)``: every message of those periods dropped);
    ``mangle``: a function of (period, bytes) returning the bytes sent (e.g.
    a malformed message), or None. ``every`` m > 1: only the messages of
    every m-th period pass (the others superseded, as a guard computing one
    status in m: each command then held m periods)."""

    def __init__(
        self, *, delay_periods=0, drop=0.0, bursts=(), seed=0, mangle=None, every=1
    ):
        if isinstance(every, bool) or not (isinstance(every, int) and every >= 1):
            raise ConfigurationError(f"every={every!r} must be an integer >= 1")
        self.every = every
        self.delay = int(delay_periods)
        self.drop = float(drop)
        self.bursts = list(bursts)
        self.mangle = mangle
        self._rng = np.random.default_rng(seed)
        self._queue = deque()
        self.dropped = 0

    def Send(self, k: int, data: bytes) -> None:
        """A message of period ``k``."""
        if self.mangle is not None:
            data = self.mangle(k, data)
        if k % self.every:
            return
        if any(a <= k < a + n for a, n in self.bursts) or (
            self.drop and self._rng.random() < self.drop
        ):
            self.dropped += 1
            return
        self._queue.append((k + self.delay, data))

    def Due(self, k: int) -> list[bytes]:
        """The messages to deliver at period ``k``."""
        out = []
        while self._queue and self._queue[0][0] <= k:
            out.append(self._queue.popleft()[1])
        return out


@dataclass
class LoopResult:
    """A run of :func:`RunInProcess`: per period, the arm's time, q, v and
    whether its watchdog acted; the guard's records."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    watchdog: np.ndarray
    records: list = field(default_factory=list)
    guard: GuardCore | None = None
    arm: SimArm | None = None


class _ArmClock:
    def __init__(self):
        self.arm = None

    def __call__(self) -> float:
        return self.arm.context.get_time()


def RunInProcess(
    arm: SimArm,
    commander: WaypointCommander,
    guard: GuardCore | None,
    duration_s: float,
    *,
    status_link: FaultyLink | None = None,
    command_link: FaultyLink | None = None,
    nominal_link: FaultyLink | None = None,
    commander_dies_s: float | None = None,
    guard_dies_s: float | None = None,
) -> LoopResult:
    """The closed loop (module docstring); ``guard`` None: the commander
    drives the arm directly. ``guard.clock`` must be the arm's time (see
    :func:`ArmClock`). ``*_dies_s``: that node stops at that time."""
    lcm = DrakeLcm("memq://")
    status_link = status_link or FaultyLink()
    command_link = command_link or FaultyLink()
    nominal_link = nominal_link or FaultyLink()
    to_commander, to_arm = [], []
    node, records = None, []
    if guard is not None:
        node = GuardNode(
            guard,
            lcm,
            status_channel="STATUS",
            nominal_channel="NOMINAL",
            command_channel="COMMAND",
            log=MemoryLog(),
        )
        records = node.log.records
        lcm.Subscribe("COMMAND", lambda d: to_arm.append(bytes(d)))
    lcm.Subscribe("STATUS", lambda d: to_commander.append(bytes(d)))
    steps = round(duration_s / arm.period_s)
    t, q, v, wd = [], [], [], []
    records = records if node is not None else []
    for k in range(steps):
        now = arm.context.get_time()
        status_link.Send(k, arm.Status().encode())
        for data in status_link.Due(k):
            lcm.Publish("STATUS", data)
        lcm.HandleSubscriptions(0)
        # The commander answers the statuses it got (its nominal goes to the
        # guard, or straight to the arm).
        alive = commander_dies_s is None or now < commander_dies_s
        for data in to_commander:
            nominal = commander.OnStatus(data)
            if nominal is not None and alive:
                nominal_link.Send(k, nominal.encode())
        to_commander.clear()
        for data in nominal_link.Due(k):
            if guard is None:
                command_link.Send(k, data)
            else:
                lcm.Publish("NOMINAL", data)
        if node is not None and (guard_dies_s is None or now < guard_dies_s):
            # The guard's round: the status and the nominal of this period.
            lcm.HandleSubscriptions(0)
            n_before = len(to_arm)
            node.Spin(0)
            lcm.HandleSubscriptions(0)
            for data in to_arm[n_before:]:
                command_link.Send(k, data)
            del to_arm[:]
        for data in command_link.Due(k):
            arm.OnCommand(data)
        arm.Step()
        t.append(arm.context.get_time())
        q.append(arm.q)
        v.append(arm.v)
        wd.append(arm.last_watchdog)
    return LoopResult(
        np.array(t), np.array(q), np.array(v), np.array(wd), records, guard, arm
    )


def ArmClock(arm: SimArm):
    """A clock (seconds) that reads ``arm``'s time, for an in-process guard."""
    clock = _ArmClock()
    clock.arm = arm
    return clock
