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


class SerialClosed(OSError):
    """The port went away (unplugged, pty closed)."""


class SerialStream:
    """A serial port read and written from the asyncio loop."""

    def __init__(self, port: serial.Serial):
        self._port = port
        self._fd = port.fileno()
        self._loop = asyncio.get_running_loop()
        self._chunks: asyncio.Queue[bytes | BaseException] = asyncio.Queue()
        self._out = bytearray()
        self._closed = False
        self._writer_registered = False
        self.bytes_in = 0
        self.bytes_out = 0
        os.set_blocking(self._fd, False)
        self._loop.add_reader(self._fd, self._on_readable)

    @classmethod
    async def open(cls, path: str, baudrate: int) -> "SerialStream":
        """Open ``path`` at ``baudrate`` 8N1, raw. Raises ``OSError`` when it is not there."""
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
        self.bytes_in += len(data)
        self._chunks.put_nowait(data)

    def _fail(self, exc: BaseException) -> None:
        if not self._closed:
            self._unregister()
            self._chunks.put_nowait(exc)

    def _unregister(self) -> None:
        try:
            self._loop.remove_reader(self._fd)
            if self._writer_registered:
                self._loop.remove_writer(self._fd)
                self._writer_registered = False
        except (ValueError, OSError):
            pass

    async def read(self) -> bytes:
        """The next chunk of bytes (at least one). Raises OSError when the port is gone."""
        item = await self._chunks.get()
        if isinstance(item, BaseException):
            self._chunks.put_nowait(item)  # keep failing for later readers
            raise item
        return item

    def write(self, data: bytes) -> None:
        """Queue bytes for the port; never blocks the loop."""
        if self._closed:
            raise SerialClosed(errno.EIO, f"{self.path}: closed")
        self._out += data
        self._flush()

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
            self.bytes_out += n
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
