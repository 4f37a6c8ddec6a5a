"""Asyncio access to a serial port (a real tty, a USB converter or a pty of a fake device).

pyserial opens and configures the port (raw mode, bit rate); the asyncio loop then reads
the file descriptor without blocking. A USB unplug or a closed pty shows up as an
``OSError`` (EIO/ENXIO) from :meth:`SerialStream.read`, which drivers treat as
"disconnected" and answer by reopening.
"""

from __future__ import annotations

import asyncio
import errno
import os

import serial

from symeterd.drivers import memlink


# Bytes queued for a port that does not take them (a receiver that stopped reading, a
# converter with flow control stuck): 64 KiB is > 5 s at 115200 bit/s; beyond it writes are
# refused (counted in ``out_dropped_bytes``) instead of growing the buffer without bound.
MAX_OUT_BYTES = 65536


class SerialClosed(OSError):
    """The port went away (unplugged, pty closed)."""


class SerialStream:
    """A serial port read and written from the asyncio loop."""

    def __init__(self, port: serial.Serial, max_out_bytes: int = MAX_OUT_BYTES):
        self._port = port
        self.max_out_bytes = max_out_bytes
        self.out_dropped_bytes = 0
        self._fd = port.fileno()
        self._loop = asyncio.get_running_loop()
        # bytes read since the last read() and the one waiter: no queue item per chunk; a burst
        # of readable events before the reader runs is handed over as one chunk
        self._inbuf = bytearray()
        self._error: BaseException | None = None
        self._waiter: asyncio.Future | None = None
        self._out = bytearray()
        self._closed = False
        self._writer_registered = False
        os.set_blocking(self._fd, False)
        self._loop.add_reader(self._fd, self._on_readable)

    @classmethod
    async def open(cls, path: str, baudrate: int) -> "SerialStream":
        """Open ``path`` at ``baudrate`` 8N1, raw. Raises ``OSError`` when it is not there.
        A path a replay registered in :mod:`.memlink` opens its in-process port instead."""
        mem = memlink.serial_port(path)
        if mem is not None:
            return MemorySerialStream(mem)
        try:
            port = serial.Serial()
            port.port = path
            port.baudrate = baudrate
            port.timeout = 0
            port.write_timeout = 0
            port.open()
        except serial.SerialException as exc:
            raise SerialClosed(errno.ENODEV, f"cannot open {path}: {exc}") from exc
        return cls(port)

    @property
    def path(self) -> str:
        return self._port.port

    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(exc)
            return
        if not data:
            self._fail(SerialClosed(errno.EIO, f"{self.path}: end of file"))
            return
        self._inbuf += data
        self._wake()

    def _wake(self) -> None:
        w = self._waiter
        if w is not None:
            self._waiter = None
            if not w.done():
                w.set_result(None)

    def _fail(self, exc: BaseException) -> None:
        if not self._closed:
            self._unregister()
            if self._error is None:
                self._error = exc
            self._wake()

    def _unregister(self) -> None:
        try:
            self._loop.remove_reader(self._fd)
            if self._writer_registered:
                self._loop.remove_writer(self._fd)
                self._writer_registered = False
        except (ValueError, OSError):
            pass

    async def read(self) -> bytes:
        """All bytes received since the last call (at least one; waits for them). Raises
        OSError when the port is gone (once the bytes read before that were returned)."""
        while not self._inbuf:
            if self._error is not None:
                raise self._error  # keeps failing for later readers
            if self._waiter is not None:
                raise RuntimeError("SerialStream.read() is already being awaited")
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        data = bytes(self._inbuf)
        self._inbuf.clear()
        return data

    def write(self, data: bytes) -> bool:
        """Queue bytes for the port; never blocks the loop. False (nothing queued, counted in
        ``out_dropped_bytes``) when the bytes would take the queue past ``max_out_bytes``."""
        if self._closed:
            raise SerialClosed(errno.EIO, f"{self.path}: closed")
        if len(self._out) + len(data) > self.max_out_bytes:
            self.out_dropped_bytes += len(data)
            return False
        self._out += data
        self._flush()
        return True

    def _flush(self) -> None:
        while self._out:
            try:
                n = os.write(self._fd, self._out)
            except BlockingIOError:
                break
            except OSError as exc:
                self._out.clear()
                self._fail(exc)
                return
            del self._out[:n]
        if self._out and not self._writer_registered:
            self._loop.add_writer(self._fd, self._flush)
            self._writer_registered = True
        elif not self._out and self._writer_registered:
            self._loop.remove_writer(self._fd)
            self._writer_registered = False

    @property
    def pending_out(self) -> int:
        return len(self._out)

    def close(self) -> None:
        if self._closed:
            return
        self._unregister()
        self._closed = True
        try:
            self._port.close()
        except (OSError, serial.SerialException):
            pass


class MemorySerialStream(SerialStream):
    """A :class:`SerialStream` on an in-process port (:class:`.memlink.MemorySerialPort`, a
    replay's): the device's chunks land in the same read buffer a tty read fills, and what the
    driver writes goes to the device at once."""

    def __init__(self, port: memlink.MemorySerialPort, max_out_bytes: int = MAX_OUT_BYTES):
        self._mem = port
        self.max_out_bytes = max_out_bytes
        self.out_dropped_bytes = 0
        self._loop = asyncio.get_running_loop()
        self._inbuf = bytearray()
        self._error: BaseException | None = None
        self._waiter: asyncio.Future | None = None
        self._out = bytearray()
        self._closed = False
        self._writer_registered = False
        port.attach(self)

    @property
    def path(self) -> str:
        return self._mem.path

    def deliver(self, data: bytes) -> None:
        """The device's bytes, as one read of the port."""
        if not self._closed and self._error is None:
            self._inbuf += data
            self._wake()

    def _unregister(self) -> None:
        self._mem.detach(self)

    def _flush(self) -> None:
        if self._out:
            data = bytes(self._out)
            self._out.clear()
            self._mem.on_bytes(data)

    def close(self) -> None:
        if not self._closed:
            self._unregister()
            self._closed = True
