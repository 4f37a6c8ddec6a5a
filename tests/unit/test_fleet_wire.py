"""The fleet's payloads and topics (symeterd/fleet/wire.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from symeterd import geo
from symeterd.config import Config
from symeterd.fleet import wire
from symeterd.fleet.merge import PASSES, SURFACE, TileDelta

T = 32


def surface_tile(rng) -> TileDelta:
    h = (rng.uniform(0.5, 4.0, (T, T))).astype(np.float32)
    h[rng.random((T, T)) < 0.3] = np.nan
    var = np.exp(rng.uniform(np.log(1e-6), np.log(1e-1), (T, T))).astype(np.float32)
    var[np.isnan(h)] = np.nan
    seen = np.where(np.isnan(h), 0, 1_760_000_000_000 + rng.integers(0, 600_000, (T, T))).astype(np.int64)
    return TileDelta("tractor-1", SURFACE, 17, 1_760_000_000_000, 42, 0, height_m=h, variance_m2=var, seen_ms=seen)


def test_a_surface_tile_survives_the_wire_within_its_quanta():
    d = surface_tile(np.random.default_rng(1))
    buf = wire.encode_tile(d, 1234)
    back = wire.decode_tile(buf)
    assert (back.source, back.layer, back.tile, back.epoch, back.seq) == ("tractor-1", SURFACE, 17, d.epoch, 42)
    assert wire.peek_grid(buf) == 1234
    known = np.isfinite(d.height_m)
    assert np.array_equal(np.isfinite(back.height_m), known)
    assert np.abs(back.height_m[known] - d.height_m[known]).max() <= 0.0005 + 1e-6
    assert np.abs(np.log2(back.variance_m2[known] / d.variance_m2[known])).max() <= 1 / 64 + 1e-6  # half a code
    lag = d.seen_ms[known] - back.seen_ms[known]
    assert lag.min() >= 0 and lag.max() < wire.TIME_UNIT_MS and (back.seen_ms[~known] == 0).all()
    assert len(buf) < 6 * T * T  # compressed below the raw 8 bytes per cell
    assert wire.quantise(back) == back  # a second trip changes nothing: every tractor holds the same bits


def test_a_passes_tile_is_exact():
    p = np.random.default_rng(2).integers(0, 40, (T, T)).astype(np.int32)
    d = TileDelta("b", PASSES, 3, 5, 6, 1_760_000_000_123, passes=p)
    back = wire.decode_tile(wire.encode_tile(d, 0))
    assert back.session == 1_760_000_000_123 and np.array_equal(back.passes, p) and back == d


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 400), st.integers(0, 255))
def test_damaged_payloads_raise_wire_error_only(junk, cut, flip):
    good = wire.encode_tile(surface_tile(np.random.default_rng(3)), 7)
    for buf in (junk, good[:cut], good[:cut] + bytes([flip]) + good[cut + 1:], good + junk):
        try:
            d = wire.decode_tile(buf)
        except wire.WireError:
            continue
        assert d.height_m.shape == (T, T)  # a flip that still decodes: a well-formed tile


def test_names_that_are_not_topic_levels_are_refused():
    d = TileDelta("a/#", PASSES, 0, 1, 1, 0, passes=np.zeros((T, T), np.int32))
    with pytest.raises(wire.WireError, match="topic-safe"):
        wire.encode_tile(d, 0)


def test_topics_per_silo_and_tractor():
    uid = wire.silo_uid(Config().silo)
    assert len(uid) == 12 and uid == wire.silo_uid(Config().silo)
    t = wire.tile_topic(uid, "t1", SURFACE, 12)
    assert t == f"symeter/v1/silo/{uid}/tiles/t1/surface/12"
    assert wire.parse_topic(uid, t) == ("tiles", "t1", SURFACE, 12)
    assert wire.parse_topic(uid, wire.pose_topic(uid, "t2")) == ("pose", "t2", None, None)
    assert wire.parse_topic(uid, wire.member_topic(uid, "t2")) == ("members", "t2", None, None)
    assert wire.parse_topic(uid, f"symeter/v1/silo/other/tiles/t1/surface/1") is None
    assert wire.parse_topic(uid, f"symeter/v1/silo/{uid}/tiles/t1/heights/1") is None
    moved = Config().silo.__class__(datum_lat_deg=52.001)
    assert wire.silo_uid(moved) != uid


def test_grids_differ_in_their_digest():
    silo = Config().silo
    g = geo.SiloGrid.from_config(silo)
    g2 = geo.SiloGrid.from_config(silo.__class__(cell_m=0.1))
    assert wire.grid_digest(g) != wire.grid_digest(g2)


def test_pose_and_membership_payloads():
    buf = wire.encode_pose("t1", 1_760_000_000_000, (1.5, -2.0, 3.25), 90.0, 0.02, 4)
    p = wire.decode_pose(buf)
    assert p["source"] == "t1" and p["enu_m"] == (1.5, -2.0, 3.25) and p["fix"] == 4
    m = wire.decode_member(wire.encode_member("t1", "online", 1, 2, 3))
    assert (m["state"], m["epoch"], m["session"]) == ("online", 1, 2)
    for bad in (b"", b"{}", b"\xff" * 10, buf):
        with pytest.raises(wire.WireError):
            wire.decode_member(bad)
    with pytest.raises(wire.WireError):
        wire.decode_pose(buf[:-5])


def test_a_manifest_names_the_bucket_of_a_missing_or_older_tile():
    n = 161  # the shipped silo's tiles
    buckets = [wire.bucket_tiles(b, n) for b in range(wire.MANIFEST_BUCKETS)]
    assert [k for r in buckets for k in r] == list(range(n))  # every tile in exactly one bucket
    assert all(wire.bucket_of(k, n) == b for b, r in enumerate(buckets) for k in r)
    sent = {(layer, k): 7 + k for k in range(n) for layer in ("surface", "passes")}
    full = wire.manifest(sent, n)
    assert len(full) == 4 * wire.MANIFEST_BUCKETS and wire.manifest(dict(reversed(sent.items())), n) == full
    held = dict(sent)
    del held[("passes", 100)]  # one dropped
    held[("surface", 3)] = 1  # one older
    diff = [b for b in range(wire.MANIFEST_BUCKETS) if full[4 * b:4 * b + 4] != wire.manifest(held, n)[4 * b:4 * b + 4]]
    assert diff == sorted({wire.bucket_of(100, n), wire.bucket_of(3, n)})


def test_a_status_carries_its_manifest_and_refuses_a_bad_one():
    man = bytes(range(4 * wire.MANIFEST_BUCKETS))
    st = wire.decode_status(wire.encode_status("t1", 5, epoch=2**41, manifest=man, session=3))
    assert st["manifest"] == man and st["epoch"] == 2**41
    bad = json.loads(wire.encode_status("t1", 5, manifest=man))
    bad["manifest"] = bad["manifest"][:-8]
    with pytest.raises(wire.WireError):
        wire.decode_status(json.dumps(bad).encode())
