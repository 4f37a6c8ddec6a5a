"""In-process links for a replay (docs/recording.md, "Replay"): a serial port or a TCP peer
that lives in the daemon's own process, so the recorded bytes reach the drivers' unchanged
read paths without a pty or a loopback socket.

A driver opens its port or its connection as always (:meth:`.serialio.SerialStream.open`,
:func:`open_connection`); only when the path or the address was registered here (by the
replay, for the run's duration) does it get an in-process link instead of the OS's. The
driver then reads the same chunks through the same code (``SerialStream.read``, an asyncio
``StreamReader`` behind a ``StreamReaderProtocol``) — only the kernel round trip, the selector
and the per-read system calls are gone, which cost a replay ≈ a third of its loop's time
(docs/benchmarks.md, "Replay CPU, third round"). A live daemon registers nothing.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

# registered in-process endpoints: a serial path, or a (host, port) address
_SERIAL: dict[str, "MemorySerialPort"] = {}
_TCP: dict[tuple[str, int], "MemoryTcpPeer"] = {}
_READ_LIMIT = 1 << 16  # asyncio's StreamReader default


def _later(deliver, data: bytes) -> None:
    """Hand ``data`` over on the loop's next turn, as a pty or a socket does (its readiness is
    seen by the next select): what is already due on the loop runs before the driver reads."""
    asyncio.get_running_loop().call_soon(deliver, data)


def serial_port(path: str) -> "MemorySerialPort | None":
    return _SERIAL.get(path)


class MemorySerialPort:
    """The device end of an in-process serial port at ``path``. Bytes written while no driver
    has the port open wait for the next open, as in a pty whose slave the device keeps open."""

    def __init__(self, path: str, on_bytes: Callable[[bytes], None] = lambda data: None):
        self.path = path
        self.on_bytes = on_bytes  # what the driver sent
        self.stream = None  # the driver's open SerialStream (serialio.MemorySerialStream)
        self._pending = bytearray()
        _SERIAL[path] = self

    def attach(self, stream) -> None:
        self.stream = stream
        if self._pending:
            data, self._pending = bytes(self._pending), bytearray()
            stream.deliver(data)

    def detach(self, stream) -> None:
        if self.stream is stream:
            self.stream = None

    def write(self, data: bytes) -> None:
        if self.stream is not None:
            _later(self.stream.deliver, data)
        else:
            self._pending += data

    def close_link(self) -> None:
        pass  # a serial port has no peer close; the driver sees silence

    def close(self) -> None:
        if _SERIAL.get(self.path) is self:
            del _SERIAL[self.path]


class _MemoryTransport(asyncio.Transport):
    """The driver's end of an in-process TCP connection, under asyncio's own stream classes."""

    def __init__(self, peer: "MemoryTcpPeer", protocol: asyncio.Protocol, loop: asyncio.AbstractEventLoop):
        super().__init__({"peername": (peer.host, peer.port), "sockname": ("127.0.0.1", 0)})
        self._peer, self._protocol, self._loop = peer, protocol, loop
        self._closing = False

    def write(self, data) -> None:
        if not self._closing:
            self._peer.on_bytes(bytes(data))

    def writelines(self, list_of_data) -> None:
        self.write(b"".join(list_of_data))

    def can_write_eof(self) -> bool:
        return False

    def get_write_buffer_size(self) -> int:
        return 0  # every write is taken at once

    def get_write_buffer_limits(self) -> tuple[int, int]:
        return 0, 0

    def set_write_buffer_limits(self, high=None, low=None) -> None:
        """Nothing is buffered (every write is taken at once): there is no limit to set."""

    def pause_reading(self) -> None:
        """Nothing to hold back: the replay writes one recorded chunk and waits until the driver has read it."""

    def resume_reading(self) -> None:
        """Reading is never paused (see :meth:`pause_reading`)."""

    def is_reading(self) -> bool:
        return not self._closing

    def is_closing(self) -> bool:
        return self._closing

    def set_protocol(self, protocol) -> None:
        self._protocol = protocol

    def get_protocol(self):
        return self._protocol

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        self._peer.detach(self)
        self._loop.call_soon(self._protocol.connection_lost, None)  # as a socket transport: on the next turn

    def abort(self) -> None:
        self.close()

    def deliver(self, data: bytes) -> None:
        if not self._closing:
            self._protocol.data_received(data)

    def peer_closed(self) -> None:
        """The device closed the connection: end of stream, then the link is gone."""
        if not self._closing:
            self._protocol.eof_received()
            self.close()


class MemoryTcpPeer:
    """The device end of an in-process TCP server at (``host``, ``port``) — a replay registers
    the recorded device's own address, so what the driver sends (an NTRIP request's ``Host:``
    header) is byte for byte what it sent live: one connection at a time (a new one
    replaces the old, as the replay's loopback server did); what the driver sends goes to
    ``on_bytes``."""

    def __init__(self, host: str, port: int, on_bytes: Callable[[bytes], None] = lambda data: None):
        if (host, port) in _TCP:
            raise ValueError(f"an in-process peer is already registered at {host}:{port}")
        self.host, self.port = host, port
        self.on_bytes = on_bytes
        self.transport: _MemoryTransport | None = None
        self.connections = 0
        _TCP[(self.host, self.port)] = self

    def connect(self, transport: _MemoryTransport) -> None:
        if self.transport is not None:
            self.transport.peer_closed()
        self.transport = transport
        self.connections += 1

    def detach(self, transport) -> None:
        if self.transport is transport:
            self.transport = None

    def write(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            _later(self.transport.deliver, data)

    def close_link(self) -> None:
        if self.transport is not None:
            transport, self.transport = self.transport, None
            asyncio.get_running_loop().call_soon(transport.peer_closed)  # after the bytes written before

    def close(self) -> None:
        self.close_link()
        if _TCP.get((self.host, self.port)) is self:
            del _TCP[(self.host, self.port)]


async def open_connection(host: str, port: int, **kwds):
    """``asyncio.open_connection``, or an in-process connection to a peer registered at
    (``host``, ``port``): the same ``StreamReader``/``StreamWriter`` over an in-process transport."""
    peer = _TCP.get((host, port))
    if peer is None:
        return await asyncio.open_connection(host, port, **kwds)
    loop = asyncio.get_running_loop()
    await asyncio.sleep(0)  # a connect takes a turn of the loop, as a socket's would
    reader = asyncio.StreamReader(limit=kwds.get("limit", _READ_LIMIT), loop=loop)
    protocol = asyncio.StreamReaderProtocol(reader, loop=loop)
    transport = _MemoryTransport(peer, protocol, loop)
    peer.connect(transport)
    protocol.connection_made(transport)
    return reader, asyncio.StreamWriter(transport, protocol, reader, loop)


__all__ = ["MemorySerialPort", "MemoryTcpPeer", "open_connection", "serial_port"]
