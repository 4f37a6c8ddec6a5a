"""In-process links for a replay (drivers/memlink.py): the drivers' own stream classes over them."""

from __future__ import annotations

import asyncio

import pytest

from symeterd.drivers import memlink
from symeterd.drivers.serialio import SerialClosed, SerialStream


def test_a_registered_serial_path_opens_in_process_and_carries_both_ways(tmp_path):
    async def run():
        sent = []
        port = memlink.MemorySerialPort(str(tmp_path / "imu"), sent.append)
        try:
            port.write(b"before")  # written while no driver has the port: waits for the open
            stream = await SerialStream.open(port.path, 115200)
            assert await stream.read() == b"before"
            port.write(b"one")
            port.write(b"two")
            await asyncio.sleep(0)
            await asyncio.sleep(0)
            assert await stream.read() == b"onetwo"  # what came since the last read, as from a tty
            assert stream.write(b"req") and sent == [b"req"]
            stream.close()
            port.write(b"after")  # the next open gets it
            again = await SerialStream.open(port.path, 115200)
            assert await again.read() == b"after"
            again.close()
        finally:
            port.close()
        with pytest.raises(SerialClosed):  # unregistered: the OS's port, which is not there
            await SerialStream.open(port.path, 115200)

    asyncio.run(run())


def test_a_registered_address_connects_in_process_and_the_device_close_is_an_eof():
    async def run():
        sent = []
        peer = memlink.MemoryTcpPeer("127.0.0.1", 1, sent.append)
        try:
            with pytest.raises(ValueError):
                memlink.MemoryTcpPeer("127.0.0.1", 1)
            reader, writer = await memlink.open_connection("127.0.0.1", 1)
            assert peer.connections == 1 and writer.get_extra_info("peername") == ("127.0.0.1", 1)
            writer.write(b"GET /\r\n")
            await writer.drain()
            assert sent == [b"GET /\r\n"]
            peer.write(b"ICY 200 OK\r\n")
            peer.write(b"rtcm")
            peer.close_link()  # after the bytes written before it
            assert await reader.readline() == b"ICY 200 OK\r\n"
            assert await reader.read(100) == b"rtcm"
            assert await reader.read(100) == b""
            writer.close()
            await writer.wait_closed()
        finally:
            peer.close()

    asyncio.run(run())


def test_an_address_not_registered_is_a_real_connection():
    async def run():
        got = asyncio.get_running_loop().create_future()

        async def serve(reader, writer):
            got.set_result(await reader.read(10))
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        host, port = server.sockets[0].getsockname()[:2]
        try:
            reader, writer = await memlink.open_connection(host, port)
            writer.write(b"hello")
            assert await asyncio.wait_for(got, 5.0) == b"hello"
            writer.close()
        finally:
            server.close()
            await server.wait_closed()

    asyncio.run(run())
