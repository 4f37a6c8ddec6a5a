"""Bounded output towards a serial device that stops reading (a real pty whose far end is
never read): the queue stays capped and what is refused is counted."""

from __future__ import annotations

import asyncio
import os
import time

import pytest

from symeterd.config import GnssConfig
from symeterd.drivers import gnss as gnss_mod
from symeterd.drivers.gnss import GnssDriver
from symeterd.drivers.serialio import MAX_OUT_BYTES, SerialStream
from symeterd.timebase import MonotonicClock

pytestmark = [pytest.mark.hil, pytest.mark.timeout(60)]


@pytest.fixture
def deaf_pty():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    yield path
    os.close(slave)
    os.close(master)


async def test_serial_output_queue_is_capped_when_the_device_stops_reading(deaf_pty):
    stream = await SerialStream.open(deaf_pty, 115200)
    try:
        chunk = b"x" * 1000
        accepted = sum(stream.write(chunk) for _ in range(1000))  # 1 MB towards a deaf device
        assert stream.pending_out <= MAX_OUT_BYTES
        assert stream.out_dropped_bytes == (1000 - accepted) * len(chunk) > 0
    finally:
        stream.close()


async def test_rtcm_to_a_receiver_that_stops_reading_is_dropped_and_counted(deaf_pty):
    clock = MonotonicClock()
    driver = GnssDriver(GnssConfig(port=deaf_pty, stall_timeout_s=60.0), clock, lambda m: None)
    task = asyncio.create_task(driver.run())
    try:
        t0 = time.monotonic()
        while driver._stream is None:
            assert time.monotonic() - t0 < 5, "the driver did not open the pty"
            await asyncio.sleep(0.01)
        frame = b"\xd3" + b"r" * 499
        sent = sum(driver.write_rtcm(frame) for _ in range(2000))
        assert driver._stream.pending_out <= gnss_mod.RTCM_MAX_PENDING_BYTES
        c = driver.counters
        assert c["rtcm_frames_out"] == sent and c["rtcm_dropped"] == 2000 - sent > 0
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
