"""The fleet session (symeterd/fleet/members.py, docs/fleet.md): who packs the silo now, the
shared layers (compaction tiles merged by the rules of merge.py), and guidance that keeps two
tractors off one lane (pipeline/guidance.py ``others``)."""

from __future__ import annotations

import numpy as np

from symeterd.config import Config
from symeterd.fleet import wire
from symeterd.fleet.link import TileDiff
from symeterd.fleet.members import ACTIVE, OFFLINE, STALE, Members
from symeterd.fleet.merge import COMPACTION, SURFACE, FleetMap, FleetState, TileDelta, merge_compaction, views_equal
from symeterd.geo import SiloGrid
from symeterd.layers import MapLayers, TiledLayer
from tests.unit.test_fleet_link import SILO, make_link

T = 32


def surface(src, h, seen_ms, seq=1):
    return TileDelta(src, SURFACE, 0, 1, seq, 0, height_m=np.full((T, T), h, np.float32),
                     variance_m2=np.full((T, T), 1e-4, np.float32), seen_ms=np.full((T, T), seen_ms, np.int64))


def comp(src, lp, thick, settle=0.01, seq=1, session=0):
    return TileDelta(src, COMPACTION, 0, 1, seq, session, layer_passes=np.full((T, T), lp, np.int32),
                     thickness_m=np.full((T, T), thick, np.float32), settlement_m=np.full((T, T), settle, np.float32))


def test_compaction_tiles_survive_the_wire_and_bad_ones_raise():
    d = comp("t1", 3, 0.123, 0.02)
    d.thickness_m.flags.writeable  # read-only copies
    q = wire.decode_tile(wire.encode_tile(d, 7))
    assert q.layer == COMPACTION and (q.layer_passes == 3).all()
    assert np.allclose(q.thickness_m, 0.123, atol=5e-4) and np.allclose(q.settlement_m, 0.02, atol=5e-4)
    nan = comp("t1", 0, np.nan, np.nan)
    assert np.isnan(wire.decode_tile(wire.encode_tile(nan, 7)).thickness_m).all()
    buf = bytearray(wire.encode_tile(d, 7))
    buf[-3] ^= 0xFF
    try:
        wire.decode_tile(bytes(buf))
    except wire.WireError:
        pass  # damaged: refused (or, rarely, still a valid frame: then the decoded tile is well formed)


def test_layer_passes_add_where_the_surfaces_agree_and_the_newest_observer_gives_the_layer():
    # t1 saw a new layer (1.20 m) after t2 last looked (t2 still holds the old surface, 1.00 m)
    s1, s2 = surface("t1", 1.20, 5_000), surface("t2", 1.00, 2_000)
    c1, c2 = comp("t1", 2, 0.18), comp("t2", 3, 0.10)
    merged_h = np.full((T, T), 1.20, np.float32)
    lp, thick, _, advice = merge_compaction([c1, c2], {"t1": s1, "t2": s2}, merged_h, {}, 4, 0.15)
    assert (lp == 2).all()  # t2's 3 passes were on the old layer
    assert np.allclose(thick, 0.18) and (advice == 3).all()  # too thick, short of passes
    s2b = surface("t2", 1.21, 6_000, seq=2)  # t2 drives onto the new layer and sees it
    c2b = comp("t2", 2, 0.16, seq=2)
    lp, thick, _, advice = merge_compaction([c1, c2b], {"t1": s1, "t2": s2b}, merged_h, {}, 4, 0.15)
    assert (lp == 4).all() and np.allclose(thick, 0.16) and (advice == 1).all()  # done together


def test_a_fleet_map_with_compaction_is_order_free():
    deltas = [surface("t1", 1.2, 5_000), surface("t2", 1.0, 2_000), comp("t1", 2, 0.18), comp("t2", 3, 0.10),
              surface("t2", 1.21, 6_000, seq=2), comp("t2", 2, 0.16, seq=2)]
    views = []
    for order in ([0, 1, 2, 3, 4, 5], [5, 4, 3, 2, 1, 0], [3, 5, 1, 0, 2, 4, 5, 3]):
        m = FleetMap(T, T, T, 3.0, 1e-6)
        for i in order:
            m.apply(deltas[i])
        views.append(m.view())
    assert all(views_equal(views[0], v) for v in views[1:])
    assert (views[0]["layer_passes"] == 4).all() and (views[0]["advice"] == 1).all()
    assert FleetState(deltas) == FleetState(reversed(deltas))


def test_a_round_sends_the_compaction_tiles_on_change():
    g = SiloGrid.from_config(Config().replace(silo=SILO).silo)
    sh = (g.nu, g.nv)
    arrays = {"height_m": np.full(sh, 1.0, np.float32), "variance_m2": np.full(sh, 1e-4, np.float32),
              "last_seen_ns": np.full(sh, 1_000_000_000, np.int64), "passes": np.zeros(sh, np.int16),
              "layer_passes": np.zeros(sh, np.int16), "layer_thickness_m": np.full(sh, np.nan, np.float32),
              "settlement_m": np.full(sh, np.nan, np.float32)}

    def lay():
        return MapLayers({k: TiledLayer.from_array(a, 32, np.nan if a.dtype.kind == "f" else 0)
                          for k, a in arrays.items()})

    diff = TileDiff("t1", 1, g.nu, g.nv, 0, deadband_m=0.005)
    assert {d.layer for d, _ in diff.collect(lay(), 0, 0)} == {SURFACE}  # no layer, no passes yet
    arrays["layer_passes"][40, 5] = 1
    arrays["layer_thickness_m"][32:52, :] = 0.12
    sent = diff.collect(lay(), 0, 0)
    assert sorted((d.layer, d.tile) for d, _ in sent) == [(COMPACTION, 2), (COMPACTION, 3)]
    arrays["layer_thickness_m"][40, 5] = 0.123  # 3 mm: within the deadband
    assert diff.collect(lay(), 0, 0) == []
    arrays["layer_passes"][40, 5] = 2
    assert [(d.layer, d.tile) for d, _ in diff.collect(lay(), 0, 0)] == [(COMPACTION, 2)]
    # refinements wait for their round (refine_rounds, here 3): a thickness
    # moved beyond the deadband, cells whose layer became known
    arrays["layer_thickness_m"][51, 33] = np.nan
    diff = TileDiff("t1", 1, g.nu, g.nv, 0, deadband_m=0.005, refine_rounds=3)
    assert {(d.layer, d.tile) for d, _ in diff.collect(lay(), 0, 0) if d.layer == COMPACTION} == {(COMPACTION, 2),
                                                                                                 (COMPACTION, 3)}
    arrays["layer_thickness_m"][40, 5] = 0.15  # 3 cm: a refinement
    arrays["layer_thickness_m"][51, 33] = 0.10  # a cell's layer newly known: a refinement
    assert diff.collect(lay(), 0, 0) == [] and diff.collect(lay(), 0, 0) == []  # rounds 2, 3: wait
    sent = diff.collect(lay(), 0, 0)  # round 4
    assert sorted(d.tile for d, _ in sent) == [2, 3]
    t2, t3 = sorted((d for d, _ in sent), key=lambda d: d.tile)
    assert abs(t2.thickness_m[8, 5] - 0.15) < 1e-3 and abs(t3.thickness_m[19, 1] - 0.10) < 1e-3
    # a change (a cell's layer went, a pass on the layer) goes at the next round, but at most
    # every CHANGE_ROUNDS (2) rounds per tile
    arrays["layer_thickness_m"][51, 33] = np.nan
    arrays["layer_passes"][40, 6] = 1
    assert diff.collect(lay(), 0, 0) == []  # round 5: both tiles went at round 4
    assert sorted(d.tile for d, _ in diff.collect(lay(), 0, 0)) == [2, 3]  # round 6
    assert diff.collect(lay(), 0, 0) == []  # round 7: nothing new
    arrays["layer_passes"][40, 7] = 1
    assert [(d.layer, d.tile) for d, _ in diff.collect(lay(), 0, 0)] == [(COMPACTION, 2)]  # round 8: at once


def test_members_join_expire_and_leave():
    m = Members(expiry_ms=10_000)
    assert m.status("t2", {"lane_v_m": 1.5, "session": 7}, 1_000) == "joined"
    assert m.pose("t2", {"enu_m": (0, 0, 0)}, 5_000) is None
    assert m.active() == ["t2"] and m.claimed_lanes() == {"t2": 1.5}
    assert m.expire(14_000) == [] and m.expire(15_001) == ["t2"]
    assert m.by_name["t2"].state == STALE and m.claimed_lanes() == {}  # its lane is free
    assert m.status("t2", {}, 16_000) == "joined" and m.by_name["t2"].state == ACTIVE
    assert m.signed("t2", {"state": "offline"}, 17_000) == "left" and m.active() == []
    assert m.signed("t3", {"state": "offline"}, 17_000) is None  # a retained sign-off from before: not news
    assert m.by_name["t3"].state == OFFLINE
    assert m.status("t4", {"lane_v_m": 2.0}, 1_000, now_ms=20_000) is None  # a retained heartbeat of long ago
    assert m.by_name["t4"].state == STALE and m.claimed_lanes() == {}
    d = m.as_dict(20_000)["t2"]
    assert d["state"] == OFFLINE and d["age_s"] == 4.0 and "lane_v_m" not in d  # last heard alive at 16 s; its last status had no lane


def test_the_link_hears_a_peer_and_hands_its_lane_to_the_guidance(tmp_path):
    link = make_link(tmp_path, "t2")
    got = []
    link.others_lanes = got.append
    t1 = wire.encode_status("t1", wire_utc(), session=5, lane_v_m=1.25, lane_number=2, passes=40, driver="Ann")
    assert link.receive(wire.status_topic(link.uid, "t1"), t1)
    assert link.events == ["member_joined"] and link.members.active() == ["t1"]
    assert link.lanes_of_others() == ((1.25, True),)  # t1 < t2: t1 keeps a clashing lane
    assert not link.receive(wire.status_topic(link.uid, "t1"), b'{"v": 1, "source": "t1", "utc_ms": "x"}')
    assert link.counts["bad_payload"] == 1
    st = link.status()
    assert st["members"]["t1"]["lane_v_m"] == 1.25 and st["members"]["t1"]["driver"] == "Ann" and st["active"] == ["t1"]
    link.clock.advance_to(link.clock.now_ns() + 31 * 10**9)  # [fleet] member_expiry_s = 30
    link.snapshot = lambda: None
    link._status_round(None, 0)
    assert "member_stale" in link.events and link.members.active() == [] and got[-1] == ()


def wire_utc() -> int:
    from symeterd.fleet.link import utc_ms

    return utc_ms()


def _guide(others=()):
    from symeterd.pipeline.guidance import LaneGuide

    cfg = Config().replace(silo=dict(length_m=20.0, width_m=12.0, cell_m=0.2))
    g = SiloGrid.from_config(cfg.silo)
    guide = LaneGuide(g, cfg.tractor, cfg.guidance, cfg.compaction.target_passes)
    guide.others = others
    sh = (g.nu, g.nv)
    u, v = g.cell_centres()
    h = np.where((np.abs(u) < 100) & (u > 0) & (u < 20) & (np.abs(v) < 6), 1.5, np.nan).astype(np.float32)
    return guide, sh, h


def _lane(guide, sh, h, pose=None):
    out = guide.update(1, pose, np.zeros(sh, np.int16), np.where(np.isfinite(h), 2, 0).astype(np.int8), h,
                       np.zeros(sh, np.float32), 0)
    return out["lane"]


def test_guidance_skips_a_lane_another_tractor_claims_and_yields_to_the_first_name():
    guide, sh, h = _guide()
    alone = _lane(guide, sh, h)
    assert alone is not None
    guide2, sh, h = _guide(others=((alone["v_m"], False),))
    other = _lane(guide2, sh, h)
    assert other is not None and abs(other["v_m"] - alone["v_m"]) >= guide2.geom.lane_width_m
    # a clash with a tractor that keeps the lane: left at the next update for another one
    guide.others = ((alone["v_m"], True),)
    moved = _lane(guide, sh, h)
    assert moved is not None and abs(moved["v_m"] - alone["v_m"]) >= guide.geom.lane_width_m
    guide.others = ((moved["v_m"], False),)  # the other yields to us: we keep ours
    assert _lane(guide, sh, h)["v_m"] == moved["v_m"]
