"""A CAN channel between two processes of one machine: python-can interface ``unixcan``.

python-can's ``virtual`` bus lives in one interpreter, so emulators on it take the host's
interpreter lock from under the control loop; Linux's ``vcan`` needs a kernel module and
privileges a test machine may not have. This interface carries socketcan's own frames
between two nodes of a channel, ``host`` and ``device``, as Unix datagrams: the frame is
``struct can_frame``, built and captured by python-can's socketcan code, and the kernel
stamps each frame as it is sent, as socketcan stamps a frame as it comes off the wire. So a
host on it pays what it pays on socketcan, a system call per frame, and the emulators can
run in a process of their own (benchmarks/can_bus.py).

Like a real bus, a frame that no node is there to acknowledge is an error, and a node that
does not read its queue loses nothing silently: a sender waits for room, then fails.
Linux only: the channel's addresses are in the abstract socket namespace.
"""

from __future__ import annotations

import contextlib
import errno
import socket
from typing import Any

import can

from control.hardware.canframe import SocketLink, encode_message

NODES = ("host", "device")


def address(channel: str, node: str) -> bytes:
    """The abstract-namespace address of one node of a channel."""
    return b"\0robocopilot-can/" + channel.encode() + b"/" + node.encode()


class UnixCanBus(can.BusABC):
    """One node (``host`` or ``device``) of a two-node channel; frames go to the other."""

    def __init__(self, channel: Any = None, node: str = "host", send_timeout: float = 0.1,
                 **kwargs: Any) -> None:
        if not channel or not isinstance(channel, str):
            raise can.CanInitializationError(f"unixcan needs a channel name, got {channel!r}")
        if node not in NODES:
            raise can.CanInitializationError(
                f"unixcan node must be one of {', '.join(NODES)}, got {node!r}")
        self.channel = channel
        self.channel_info = f"unixcan channel {channel!r}, node {node}"
        self._peer = address(channel, NODES[1 - NODES.index(node)])
        self.socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self.socket.bind(address(channel, node))
        except OSError as e:
            self.socket.close()
            if e.errno == errno.EADDRINUSE:
                raise can.CanInitializationError(
                    f"unixcan channel {channel!r} already has a {node} node") from e
            raise can.CanInitializationError(f"cannot open unixcan {channel!r}: {e}") from e
        # The hot path of a bus on this channel (control.hardware.canframe) and python-can's
        # API below share one link, so both wait for room and report errors alike.
        self.link = SocketLink(self.socket, channel, send_timeout, connect=self._connect)
        super().__init__(channel=channel, **kwargs)
        # The other node may be there already (an emulator started first).
        with contextlib.suppress(can.CanOperationError):
            self.link.reach()

    def _connect(self) -> None:
        # Connected both ways, two datagram sockets are bounded by their buffers (hundreds
        # of frames, as socketcan's are) rather than by the system's datagram queue length
        # (10), at which two nodes each waiting for room in the other's queue would lock.
        # A node connects when it opens (if the other is there), when it first sends, and
        # when it first hears the other.
        try:
            self.socket.connect(self._peer)
        except (ConnectionRefusedError, FileNotFoundError) as e:
            raise can.CanOperationError(
                f"no other node on unixcan channel {self.channel!r}: frame not acknowledged",
                errno.ECONNREFUSED) from e

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.link.send_raw(encode_message(msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.link.recv(1e9 if timeout is None else timeout), False

    def fileno(self) -> int:
        return self.socket.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.socket.close()
