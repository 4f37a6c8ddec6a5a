"""Real Xsens capture framed by our MT codec (symeterd/drivers/mt.py).

``xsens/xsens-go/mtdata2-output.bin`` holds 100 frames recorded from a real MTi-G-710
(einride/xsens-go testdata, see ../shared/data/README.md). They are MTData2 (0x36), not the
MTi-28A's legacy MTData, so this test exercises the shared Xbus framing (FA FF MID LEN ...
CS, PROTOCOLS §2.2), checksums and resynchronisation, not the legacy payload decoder.
``mtdata2-messages.golden`` lists the same frames as hex, one per line: the independent
expected value.
"""

from __future__ import annotations

import random

import pytest

from symeterd.drivers import mt

from tests.conftest import SHARED_DATA

DATA = SHARED_DATA / "xsens" / "xsens-go"


@pytest.fixture(scope="module")
def capture() -> bytes:
    return (DATA / "mtdata2-output.bin").read_bytes()


@pytest.fixture(scope="module")
def golden() -> list[bytes]:
    return [bytes.fromhex(line.strip()) for line in (DATA / "mtdata2-messages.golden").read_text().splitlines() if line.strip()]


def test_all_frames_framed_with_valid_checksums(capture, golden):
    reader = mt.FrameReader()
    frames = list(reader.feed(capture)) + list(reader.flush())
    assert len(frames) == 100 == len(golden)
    assert [f.raw for f in frames] == golden
    assert b"".join(golden) == capture  # nothing between or after the frames
    for f in frames:
        assert f.mid == 0x36
        assert f.raw[:2] == b"\xfa\xff"
        assert sum(f.raw[1:]) % 256 == 0
        assert len(f.data) == f.raw[3]  # all short form in this capture
    assert reader.counters.bad_checksum == 0
    assert reader.counters.resyncs == 0
    assert reader.counters.garbage_bytes == 0


@pytest.mark.parametrize("seed", range(5))
def test_random_chunking_gives_the_same_frames(capture, golden, seed):
    rng = random.Random(seed)
    reader = mt.FrameReader()
    out, i = [], 0
    while i < len(capture):
        n = rng.randint(1, 300)
        out.extend(f.raw for f in reader.feed(capture[i : i + n]))
        i += n
    assert out == golden


def test_resync_after_prepended_garbage(capture, golden):
    # noise, a lone preamble, a false header whose length runs into the first real frame
    garbage = bytes(range(0, 0xF0, 7)) + b"\xfa\x00\xfa\xff\x36\x30\x01\x02" + b"\xfa"
    reader = mt.FrameReader()
    frames = [f.raw for f in reader.feed(garbage + capture)] + [f.raw for f in reader.flush()]
    assert frames == golden
    assert reader.counters.resyncs >= 1
    assert reader.counters.bad_checksum >= 1  # the false header was refuted by its checksum
    assert reader.counters.garbage_bytes == len(garbage)


def test_damaged_frames_are_counted_and_skipped(capture, golden):
    offsets = [0]
    for g in golden:
        offsets.append(offsets[-1] + len(g))
    data = bytearray(capture)
    data[offsets[10] + 20] ^= 0x10  # bit flip inside frame 10
    del data[offsets[50] + 30 : offsets[51]]  # frame 50 truncated (the next frame follows)
    reader = mt.FrameReader()
    frames = [f.raw for f in reader.feed(bytes(data))] + [f.raw for f in reader.flush()]
    expected = [g for k, g in enumerate(golden) if k not in (10, 50)]
    assert frames == expected
    assert reader.counters.bad_checksum >= 2
