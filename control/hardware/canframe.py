"""The hot path of a CAN bus: frames in and out with as little per frame as the bus allows.

A cycle moves 64 frames over four buses. Through python-can's ``Message`` API a frame on
socketcan costs a ``select``, a ``recvmsg``, the parsing of flags the MIT protocol never
uses, and a search for the payload's DLC on every send: 30–40 µs per frame on a 2-core VM,
2 ms per cycle, as much as the bus's own time (benchmarks/can_bus.py). Where a python-can bus
is a socket carrying ``struct can_frame`` (socketcan's raw socket, and unixcan), the frames
here go straight through that socket: a send is one system call on bytes packed once per
motor, a receive one ``recvmsg`` without a ``select`` while frames are queued. Every other
interface (``virtual``, a logging wrapper, vendor drivers) goes through python-can as before.

Both ways hand back python-can ``Message`` objects, so what reads them (error frames
included, control.hardware.can_errors) is the same on every interface.
"""

from __future__ import annotations

import contextlib
import errno
import select
import socket
import struct
import time
from collections.abc import Callable
from typing import Protocol

import can

# struct can_frame (<linux/can.h>): can_id with its flag bits, len, pad, res, len8_dlc, data.
FRAME = struct.Struct("=IB3x8s")
FRAME_SIZE = FRAME.size
EFF_FLAG, RTR_FLAG, ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
_EFF_MASK, _SFF_MASK = 0x1FFFFFFF, 0x7FF
_SO_TIMESTAMPNS = 35  # <asm-generic/socket.h>: the kernel stamps each received frame
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
_SEND_RETRY_S = 5e-5
_NO_PEER = (errno.ENOTCONN, errno.EDESTADDRREQ, errno.ECONNREFUSED, errno.ENOENT)


def encode(can_id: int, data: bytes, *, extended: bool = False, remote: bool = False,
           error: bool = False, dlc: int | None = None) -> bytes:
    """A classic frame as ``struct can_frame``; a remote request carries its DLC, no data."""
    if len(data) > 8:
        raise ValueError(f"a classic CAN frame carries at most 8 bytes, not {len(data)}")
    flags = (EFF_FLAG if extended else 0) | (RTR_FLAG if remote else 0) | (ERR_FLAG if error
                                                                           else 0)
    length = dlc if remote and dlc is not None else len(data)
    return FRAME.pack(can_id | flags, length, b"" if remote else data)


def encode_message(msg: can.Message) -> bytes:
    return encode(msg.arbitration_id, bytes(msg.data), extended=msg.is_extended_id,
                  remote=msg.is_remote_frame, error=msg.is_error_frame, dlc=msg.dlc)


def decode(frame: bytes, timestamp: float, channel: str | None = None) -> can.Message:
    """``struct can_frame`` as a python-can ``Message``."""
    if len(frame) != FRAME_SIZE:
        raise can.CanOperationError(f"a CAN frame is {FRAME_SIZE} bytes, got {len(frame)}")
    raw_id, length, payload = FRAME.unpack(frame)
    extended = bool(raw_id & EFF_FLAG)
    remote = bool(raw_id & RTR_FLAG)
    length = min(length, 8)
    return can.Message(timestamp=timestamp,
                       arbitration_id=raw_id & (_EFF_MASK if extended else _SFF_MASK),
                       is_extended_id=extended, is_remote_frame=remote,
                       is_error_frame=bool(raw_id & ERR_FLAG), dlc=length,
                       data=None if remote else payload[:length], channel=channel,
                       check=False)


class FrameLink(Protocol):
    """What a bus's hot path needs: a frame out, a frame in by a timeout (None: none came)."""

    def send(self, can_id: int, data: bytes) -> None: ...

    def recv(self, timeout: float) -> can.Message | None: ...


class MessageLink:
    """Frames through python-can's ``Message`` API: any interface, any wrapper."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def recv(self, timeout: float) -> can.Message | None:
        return self.bus.recv(timeout=timeout)


class SocketLink:
    """Frames straight through a socket that carries ``struct can_frame`` and is stamped by
    the kernel (SO_TIMESTAMPNS): socketcan's raw socket or unixcan's.

    Errors are python-can's (``CanOperationError``), as the bus's own methods raise them.
    A full transmit queue (ENOBUFS on socketcan, EAGAIN on unixcan) is waited out for up to
    ``send_timeout``, as python-can's socketcan send waits for room, then reported.
    """

    def __init__(self, sock: socket.socket, channel: str, send_timeout: float = 0.1,
                 connect: Callable[[], None] | None = None) -> None:
        self.socket = sock
        self.channel = channel
        self.send_timeout = send_timeout
        # unixcan: how to (re)connect to the other node; a raw CAN socket needs none.
        self._connect = connect
        self._connected = connect is None
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)

    def send(self, can_id: int, data: bytes) -> None:
        self.send_raw(FRAME.pack(can_id, len(data), data))

    def send_raw(self, frame: bytes) -> None:
        give_up = 0.0
        reconnected = False
        while True:
            try:
                if not self._connected:
                    self.reach()
                self.socket.send(frame, socket.MSG_DONTWAIT)
                return
            except OSError as e:
                if e.errno in _NO_PEER and self._connect is not None and not reconnected:
                    # The other node went and may have come back: look for it once.
                    self._connected, reconnected = False, True
                    continue
                if e.errno not in (errno.EAGAIN, errno.ENOBUFS):
                    raise can.CanOperationError(
                        f"CAN send on {self.channel} failed: {e.strerror}", e.errno) from e
                now = time.monotonic()
                give_up = give_up or now + self.send_timeout
                if now >= give_up:
                    raise can.CanOperationError(
                        f"CAN send on {self.channel}: the transmit queue stayed full",
                        errno.ENOBUFS) from e
                time.sleep(_SEND_RETRY_S)

    def reach(self) -> None:
        """Connect to the other node (unixcan); CanOperationError where there is none."""
        assert self._connect is not None
        self._connect()
        self._connected = True

    def recv(self, timeout: float) -> can.Message | None:
        # Frames are usually queued already (the replies came while the loop slept): try the
        # socket first, and pay a select only to wait.
        try:
            return self._take()
        except BlockingIOError:
            if timeout <= 0:
                return None
        ready, _, _ = select.select([self.socket], [], [], timeout)
        if not ready:
            return None
        try:
            return self._take()
        except BlockingIOError:
            return None

    def _take(self) -> can.Message:
        try:
            frame, ancillary, _, _ = self.socket.recvmsg(FRAME_SIZE, _ANCILLARY,
                                                         socket.MSG_DONTWAIT)
        except BlockingIOError:
            raise
        except OSError as e:
            raise can.CanOperationError(
                f"CAN receive on {self.channel} failed: {e.strerror}", e.errno) from e
        if not self._connected:
            # A node that hears the other connects back to it, so that each is bounded by
            # its buffers rather than by the datagram queue (control.hardware.unixcan).
            with contextlib.suppress(can.CanOperationError):
                self.reach()
        stamp = time.time()
        for level, kind, value in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                seconds, nanoseconds = _TIMESPEC.unpack_from(value)
                stamp = seconds + nanoseconds * 1e-9
        return decode(frame, stamp, self.channel)


def link_for(bus: can.BusABC) -> FrameLink:
    """The fastest way to a python-can bus's frames: its socket where it is one that carries
    ``struct can_frame`` (classic CAN only), python-can's API otherwise."""
    from can.interfaces.socketcan import SocketcanBus

    from control.hardware.unixcan import UnixCanBus

    if isinstance(bus, UnixCanBus):
        return bus.link
    if isinstance(bus, SocketcanBus) and bus.protocol is can.CanProtocol.CAN_20:
        return SocketLink(bus.socket, str(bus.channel))
    return MessageLink(bus)
