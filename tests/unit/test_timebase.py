import asyncio

import numpy as np

from symeterd.timebase import OffsetEstimator, VirtualClock


def test_offset_estimator_finds_offset_under_random_delay():
    rng = np.random.default_rng(0)
    est = OffsetEstimator(window=100, fixed_delay_ns=25_000_000)
    offset = 123_456_789_000
    for k in range(500):
        sensor = k * 25_000_000
        delay = 25_000_000 + int(rng.exponential(3e6))  # sweep time + transport jitter
        est.update(sensor, sensor + offset + delay)
    assert abs(est.offset_ns - offset) < 200_000  # within 0.2 ms of the true offset


def test_offset_estimator_follows_drift():
    est = OffsetEstimator(window=50)
    for k in range(1000):
        sensor = k * 10_000_000
        drift = k * 1000  # 100 ppm
        est.update(sensor, sensor + drift + 500_000)
    assert abs(est.to_host(999 * 10_000_000) - (999 * 10_000_000 + 999_000 + 500_000)) < 60_000


def test_virtual_clock_wakes_sleepers_in_order():
    async def main():
        clock = VirtualClock(start_ns=0)
        woke = []

        async def sleeper(name, s):
            await clock.sleep(s)
            woke.append((name, clock.now_ns()))

        tasks = [asyncio.create_task(sleeper("b", 2.0)), asyncio.create_task(sleeper("a", 1.0))]
        await asyncio.sleep(0)
        for t in range(0, 3_000_000_000, 500_000_000):
            clock.advance_to(t)
            await asyncio.sleep(0)
        clock.advance_to(1)  # never backwards
        assert clock.now_ns() == 2_500_000_000
        await asyncio.gather(*tasks)
        return woke

    assert asyncio.run(main()) == [("a", 1_000_000_000), ("b", 2_000_000_000)]
