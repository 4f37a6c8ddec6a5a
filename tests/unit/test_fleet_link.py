"""The fleet link's pure parts: its config's errors, which tiles a round sends (TileDiff) and
what a received message does (FleetLink.receive), without a broker."""

from __future__ import annotations

import numpy as np
import pytest

from symeterd.config import Config, ConfigError, parse_config
from symeterd.fleet import wire
from symeterd.fleet.link import FleetLink, TileDiff
from symeterd.fleet.merge import PASSES, SURFACE, TileDelta
from symeterd.geo import SiloGrid
from symeterd.layers import MapLayers, TiledLayer
from symeterd.timebase import VirtualClock

SILO = dict(length_m=4.0, width_m=3.0, cell_m=0.1, margin_m=1.0, wall_thickness_m=0.2)  # 52 x 34 cells: 2 x 2 tiles


@pytest.mark.parametrize("fleet, key, expected", [
    ({"tractor": ""}, "fleet.tractor", "this tractor's name"),
    ({"tractor": "a/b"}, "fleet.tractor", "this tractor's name"),
    ({"tractor": "t1"}, "fleet.password_file", "the file holding the broker password"),
    ({"tractor": "t1", "password_file": "/nonexistent/pw"}, "fleet.password_file", "a readable file"),
    ({"tractor": "t1", "password_file": "EMPTY"}, "fleet.password_file", "the broker password on its first line"),
    ({"tractor": "t1", "password_file": "PW", "silo_uid": "silo #1"}, "fleet.silo_uid", "empty, or 1 to 32"),
])
def test_config_errors_name_the_key_and_the_fix(tmp_path, fleet, key, expected):
    (tmp_path / "empty").write_text("\n")
    (tmp_path / "pw").write_text("secret\n")
    fleet = {k: {"EMPTY": str(tmp_path / "empty"), "PW": str(tmp_path / "pw")}.get(v, v) for k, v in fleet.items()}
    with pytest.raises(ConfigError) as e:
        parse_config({"fleet": {"enabled": True, **fleet}}, "/etc/symeter/config.toml")
    assert e.value.key == key and expected in e.value.expected and e.value.file == "/etc/symeter/config.toml"


def test_off_by_default_and_no_checks_while_off():
    assert Config().fleet.enabled is False
    assert parse_config({"fleet": {"tractor": ""}}).fleet.tractor == ""


def layers(h, var, last, passes):
    return MapLayers({k: TiledLayer.from_array(a, 32, np.nan if a.dtype.kind == "f" else 0) for k, a in
                      {"height_m": h, "variance_m2": var, "last_seen_ns": last, "passes": passes}.items()})


def test_a_round_sends_what_moved_beyond_the_deadband_and_passes_exactly():
    g = SiloGrid.from_config(Config().replace(silo=SILO).silo)
    sh = (g.nu, g.nv)
    h, var = np.full(sh, np.nan, np.float32), np.full(sh, np.nan, np.float32)
    last, passes = np.zeros(sh, np.int64), np.zeros(sh, np.int16)
    diff = TileDiff("t1", 1, g.nu, g.nv, 0, deadband_m=0.005)
    assert diff.collect(layers(h, var, last, passes), 0, 0) == []  # nothing known: nothing sent
    h[0:40, 0:10], var[0:40, 0:10], last[0:40, 0:10] = 1.0, 1e-4, 5_000_000_000
    sent = diff.collect(layers(h, var, last, passes), 1_000, 7)
    assert sorted(d.tile for d, _ in sent) == [0, 2] and all(d.layer == SURFACE and d.seq == 2 for d, _ in sent)
    assert sent[0][0].seen_ms[0, 0] == 5_000 + 1_000  # monotonic ms + the UTC offset
    assert wire.decode_tile(sent[0][1]) == sent[0][0]  # the payload is the delta held
    h[0:40, 0:10] += 0.004  # creeping within the deadband, variance shrinking less than twofold
    var[0:40, 0:10] = 0.6e-4
    assert diff.collect(layers(h, var, last, passes), 1_000, 7) == []
    h[35, 5] += 0.002  # now 6 mm from what was sent
    passes[3, 32] = 1  # tile 1 (rows 0-31, columns 32-33)
    sent = diff.collect(layers(h, var, last, passes), 1_000, 7)
    assert sorted((d.layer, d.tile) for d, _ in sent) == [(PASSES, 1), (SURFACE, 2)]
    assert diff.collect(layers(h, var, last, passes), 1_000, 7) == []
    sent = diff.collect(layers(h, var, last, passes), 1_000, 8)  # a new session: its passes go out anew
    assert [(d.layer, d.session) for d, _ in sent] == [(PASSES, 8)]


def make_link(tmp_path, name="t1") -> FleetLink:
    pw = tmp_path / "pw"
    pw.write_text("secret\n")
    cfg = Config().replace(silo=SILO, fleet=dict(enabled=True, tractor=name, password_file=str(pw)))
    events = []
    link = FleetLink(cfg, VirtualClock(), lambda *a, **k: events.append(a[1]), lambda: None, epoch_ms=5)
    link.events = events
    return link


def test_received_tiles_are_checked_against_their_topic_and_grid(tmp_path):
    link = make_link(tmp_path)
    p = np.ones((32, 32), np.int32)
    d = TileDelta("t2", PASSES, 1, 9, 1, 3, passes=p)
    topic = wire.tile_topic(link.uid, "t2", PASSES, 1)
    assert link.receive(topic, wire.encode_tile(d, link.grid_digest))
    assert not link.receive(topic, wire.encode_tile(d, link.grid_digest))  # a duplicate: harmless
    assert link.counts["tiles_duplicate"] == 1
    assert not link.receive(wire.tile_topic(link.uid, "t2", PASSES, 2), wire.encode_tile(d, link.grid_digest))
    assert not link.receive(topic, wire.encode_tile(d, link.grid_digest + 1))
    assert not link.receive(wire.tile_topic(link.uid, "t1", PASSES, 1), wire.encode_tile(d, link.grid_digest))
    assert not link.receive("symeter/v1/silo/elsewhere/tiles/t2/passes/1", b"")
    assert link.counts["bad_payload"] == 1 and link.counts["grid_mismatch"] == 1
    assert link.counts["own_echo"] == 1 and link.counts["foreign_topic"] == 1
    assert link.events == ["bad_payload", "grid_mismatch"]
    assert link.fleet.contributions() == {"t2": 32 * 2}  # tile 1: 32 rows x the grid's last 2 columns


async def test_a_round_queues_the_changed_tiles_and_the_pose(tmp_path):
    import types

    from symeterd.messages import FixType, Pose

    link = make_link(tmp_path)
    g = SiloGrid.from_config(Config().replace(silo=SILO).silo)
    sh = (g.nu, g.nv)
    h = np.full(sh, 1.0, np.float32)
    lay = layers(h, np.full(sh, 1e-4, np.float32), np.full(sh, 2_000_000_000, np.int64), np.zeros(sh, np.int16))
    yaw = np.radians(30.0)
    pose = Pose(link.clock.now_ns(), np.array([1.0, 2.0, 0.5]), np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
                np.zeros(3), np.array([0.03, 0.04, 0.05]), np.zeros(3), FixType.RTK_FIXED)
    link.snapshot = lambda: types.SimpleNamespace(layers=lay, pose=pose)
    assert await link.publish_round() == 4  # every surface tile; no passes yet
    p = wire.decode_pose(link.outbox[wire.pose_topic(link.uid, "t1")][0])
    assert p["fix"] == 4 and abs(p["yaw_deg"] - 30.0) < 1e-4 and abs(p["std_h_m"] - 0.05) < 1e-6
    assert p["enu_m"] == (1.0, 2.0, 0.5)
    st = wire.decode_status(link.outbox[wire.status_topic(link.uid, "t1")][0])  # its heartbeat
    assert st["source"] == "t1" and "lane_v_m" not in st and st["mapping"] is False
    assert len(link.outbox) == 6 and link.fleet.view()["height_m"][0, 0] == np.float32(1.0)  # its own, merged
    assert await link.publish_round() == 0 and len(link.outbox) == 6  # nothing new; nothing acknowledged yet


def test_refinements_wait_for_their_round_and_changes_go_at_once():
    g = SiloGrid.from_config(Config().replace(silo=SILO).silo)
    sh = (g.nu, g.nv)
    h, var = np.full(sh, np.nan, np.float32), np.full(sh, np.nan, np.float32)
    last, passes = np.zeros(sh, np.int64), np.zeros(sh, np.int16)
    h[0:10, 0:10], var[0:10, 0:10], last[0:10, 0:10] = 1.0, 1e-4, 1_000_000_000
    diff = TileDiff("t1", 1, g.nu, g.nv, 0, deadband_m=0.005, refine_rounds=3)
    assert [d.tile for d, _ in diff.collect(layers(h, var, last, passes), 0, 0)] == [0]  # round 1
    h[10, 0], var[10, 0], last[10, 0] = 1.0, 1e-4, 2_000_000_000  # a newly seen cell: a refinement
    assert diff.collect(layers(h, var, last, passes), 0, 0) == []  # round 2: waits
    assert diff.collect(layers(h, var, last, passes), 0, 0) == []  # round 3: waits, the tile unchanged since
    sent = diff.collect(layers(h, var, last, passes), 0, 0)  # round 4: three rounds after the last send
    assert [d.tile for d, _ in sent] == [0] and np.isfinite(sent[0][0].height_m[10, 0])
    h[5, 5] = 1.05  # 5 cm: beyond 3 sigma (1 cm) and the deadband: a change of the surface
    # round 5: the tile went at round 4, a change waits for its next round allowed (CHANGE_ROUNDS = 2)
    assert diff.collect(layers(h, var, last, passes), 0, 0) == []
    sent = diff.collect(layers(h, var, last, passes), 0, 0)  # round 6: goes, without a change since
    assert [d.tile for d, _ in sent] == [0] and sent[0][0].height_m[5, 5] == np.float32(1.05)
    assert diff.collect(layers(h, var, last, passes), 0, 0) == []  # round 7: nothing new
    h[6, 6] = 1.05  # another change, two rounds after the last send: at once
    assert [d.tile for d, _ in diff.collect(layers(h, var, last, passes), 0, 0)] == [0]  # round 8
