"""One LCM channel read from the UDP multicast socket itself: the newest message.

Drake's LCM subscription queues one message and drops the ones that arrive
while it is full: it keeps the oldest (``lcm_subscription_set_queue_capacity``
is not bound in Python, and ``HandleSubscriptions`` holds Python's lock, so
no receive thread empties it while the filter runs). :class:`UdpmReader`
joins the bus's multicast group with a socket of its own, whose kernel
buffer queues every datagram, and returns all of them on a channel at each
:meth:`UdpmReader.Drain`: the guard computes the newest status the bus
delivered.

LCM's UDP multicast format (lcm_udpm.c): a message that fits in one datagram
is ``magic 0x4c433032 ("LC02"), sequence number`` (two big-endian uint32),
the channel name, a NUL byte, the payload. Larger (fragmented, magic "LC03")
messages are not read: a status is ~0.5 kB.
"""

import os
import select
import socket
import struct
from urllib.parse import parse_qs, urlsplit

from ptsf_drake.errors import ConfigurationError

#: LCM's default URL (lcm.c; Drake's ``kLcmDefaultUrl``).
LCM_DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"
_SHORT_MAGIC = 0x4C433032


def UdpmAddress(url: str) -> tuple[str, int] | None:
    """``(group, port)`` of a UDP multicast LCM URL (``''``: LCM_DEFAULT_URL
    from the environment, else LCM's default), None for another provider."""
    url = url or os.environ.get("LCM_DEFAULT_URL") or LCM_DEFAULT_URL
    parts = urlsplit(url)
    if parts.scheme != "udpm":
        return None
    if not parts.hostname or parts.port is None:
        raise ConfigurationError(f"lcm_url={url!r}: udpm needs udpm://GROUP:PORT")
    parse_qs(parts.query)  # ttl and the rest are the publisher's concern
    return parts.hostname, int(parts.port)


class UdpmReader:
    """The messages on ``channels`` of the UDP multicast bus at ``url``
    (module docstring); ``clock``: receipt times."""

    def __init__(self, url: str, channels, *, clock, buffer_bytes: int = 1 << 20):
        address = UdpmAddress(url)
        if address is None:
            raise ConfigurationError(f"lcm_url={url!r} is not a udpm:// URL")
        group, port = address
        self.channels = {c.encode(): c for c in channels}
        self.clock = clock
        sock = self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, buffer_bytes)
        sock.bind(("", port))
        membership = struct.pack("4s4s", socket.inet_aton(group), bytes(4))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        sock.setblocking(False)

    def Wait(self, timeout_s: float) -> bool:
        """Blocks until a datagram is waiting or ``timeout_s``; True if one is."""
        return bool(select.select([self.socket], [], [], max(timeout_s, 0.0))[0])

    def Drain(self) -> list[tuple[str, bytes, float]]:
        """Every message on the channels waiting in the socket, oldest first:
        ``(channel, data, the clock's reading when it was read)``."""
        out = []
        while True:
            try:
                datagram = self.socket.recv(65536)
            except BlockingIOError:
                return out
            if len(datagram) < 9:
                continue
            magic, _ = struct.unpack_from(">II", datagram)
            end = datagram.find(b"\0", 8)
            if magic != _SHORT_MAGIC or end < 0:
                continue
            channel = self.channels.get(datagram[8:end])
            if channel is not None:
                out.append((channel, datagram[end + 1 :], self.clock()))

    def Close(self) -> None:
        self.socket.close()
