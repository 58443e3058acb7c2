"""The guard on an LCM bus: :class:`GuardNode` (the process's loop body).

It subscribes to the status and nominal channels of a ``DrakeLcm`` and, in
:meth:`GuardNode.Spin`, handles what is pending (``HandleSubscriptions``),
computes only the newest status (older ones queued behind it are counted as
skipped: a late tick must not be followed by a later one), publishes the
command, logs the tick and, when no status came, lets the core declare the
status stale. Its handlers only copy bytes: they never raise into LCM.

The newest status. Drake's LCM subscription queues one message and drops
the ones that arrive while it is full (it keeps the oldest); it is emptied
only when the guard handles subscriptions, and the guard is single-threaded
(``HandleSubscriptions`` holds Python's lock). On a UDP multicast bus the
node therefore reads the status and nominal channels from a socket of its
own (``reader``, :class:`~ptsf_drake.bus.udpm.UdpmReader`, the command
channel too), whose kernel buffer keeps every message: the status computed
is the newest the bus delivered. Drake's LCM then only publishes (no
subscription: no receive thread beside the filter; a publish cost 1-2 ms
inside the guard process with one, under load). Without a reader
(``memq://``, in one process) it drains the bus before the filter and
between publishing and logging, and keeps the newest status drained.

Its own channel. The node listens on the driver's command channel too:
every message there that is not one it published (LCM delivers a
process's own messages back to it) is a foreign command, another publisher
reaching the arm past the guard (``GuardCore.OnForeignCommand``).
"""

import collections
import time

from pydrake.lcm import DrakeLcm

from ptsf_drake.bus.guard import GuardCore
from ptsf_drake.bus.log import TickLog
from ptsf_drake.errors import ConfigurationError

#: The URL schemes LCM has providers for ('' is the default, UDP multicast).
LCM_SCHEMES = ("udpm", "memq", "file", "tcpq")


def OpenLcm(url: str) -> DrakeLcm:
    """A ``DrakeLcm`` on ``url``; an unknown provider is an error naming the
    URL (Drake's own message goes to stderr and leaves a bus that never
    delivers)."""
    scheme = url.split("://", 1)[0] if "://" in url else None
    if url and scheme not in LCM_SCHEMES:
        allowed = ", ".join(f"{s}://..." for s in LCM_SCHEMES)
        raise ConfigurationError(
            f"lcm_url={url!r}: LCM has no such provider; use '' (the default "
            f"UDP multicast) or {allowed}"
        )
    return DrakeLcm(url)


class GuardNode:
    """``core`` on ``lcm`` (channels: status, nominal, command)."""

    def __init__(
        self,
        core: GuardCore,
        lcm,
        *,
        status_channel: str,
        nominal_channel: str,
        command_channel: str,
        log: TickLog | None = None,
        reader=None,
    ):
        self.core = core
        self.lcm = lcm
        self.command_channel = command_channel
        self.log = log
        self._statuses: list[tuple[bytes, float]] = []
        self._own: collections.deque[bytes] = collections.deque(maxlen=256)
        self._foreign_at = None  # the receipt of a foreign command to answer
        self.published = 0
        self.reader = reader
        handlers = {status_channel: self._OnStatus, nominal_channel: self._OnNominal}
        if command_channel not in handlers:
            handlers[command_channel] = self._OnCommand
        self._from_reader = handlers
        if reader is None:
            for channel, handler in handlers.items():
                lcm.Subscribe(channel, handler)

    def _OnStatus(self, data: bytes, received_s: float | None = None) -> None:
        received = self.core.clock() if received_s is None else received_s
        self._statuses.append((bytes(data), received))

    def _OnNominal(self, data: bytes, received_s: float | None = None) -> None:
        received = self.core.clock() if received_s is None else received_s
        self.core.OnNominal(bytes(data), received)

    def _OnCommand(self, data: bytes, received_s: float | None = None) -> None:
        data = bytes(data)
        try:
            self._own.remove(data)  # one of ours, back from the bus
        except ValueError:
            received = self.core.clock() if received_s is None else received_s
            if self.core.OnForeignCommand(data, received):
                self._foreign_at = received

    def _Drain(self, timeout_ms: int = 0) -> int:
        if self.reader is not None:
            if timeout_ms:
                self.reader.Wait(1e-3 * timeout_ms)
            timeout_ms = 0
        handled = self.lcm.HandleSubscriptions(timeout_ms)
        while more := self.lcm.HandleSubscriptions(0):
            handled += more
        if self.reader is not None:
            messages = self.reader.Drain()
            for channel, data, received in messages:
                self._from_reader[channel](data, received)
            handled += len(messages)
        return handled

    def _Emit(self, tick) -> None:
        """Publishes the tick's command, drains the bus, logs the tick: a
        command published is in the log before anything else is done."""
        if tick.command is not None:
            data = tick.command.encode()
            self._own.append(data)
            self.lcm.Publish(self.command_channel, data)
            self.published += 1
        self._Drain()
        if self.log is not None:
            self.log.Write(tick.record)

    def Spin(self, timeout_ms: int = 0) -> int:
        """One round (module docstring); returns the messages handled."""
        # No wait when the last round's drain already holds a status.
        handled = self._Drain(0 if self._statuses else timeout_ms)
        if self._statuses:
            statuses, self._statuses = self._statuses, []
            if len(statuses) > 1:
                self.core.NoteSuperseded(len(statuses) - 1)
            data, received = statuses[-1]
            tick = self.core.OnStatus(data, received)
        else:
            tick = self.core.OnIdle(self.core.clock())
        if tick is not None:
            self._Emit(tick)
        if self._foreign_at is not None:  # one hold a round, however many
            answer = self.core.AnswerForeignCommand(self._foreign_at)
            self._foreign_at = None
            if answer is not None:
                self._Emit(answer)
        return handled

    def SpinFor(self, seconds: float, timeout_ms: int = 1) -> None:
        """Spins for ``seconds`` of wall time."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.Spin(timeout_ms)
