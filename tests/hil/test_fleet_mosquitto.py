"""The fleet link against a real Mosquitto on loopback (symeterd/fleet/link.py, docs/fleet.md):
password users, two tractors exchanging tiles, a broker restart that loses nothing, a late
joiner catching up from the retained tiles, bad payloads counted."""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import shutil
import signal
import socket
import subprocess
import types
from pathlib import Path

import numpy as np
import pytest

from symeterd.config import Config
from symeterd.fleet import wire
from symeterd.fleet.link import FleetLink
from symeterd.fleet.merge import PASSES, TileDelta, views_equal
from symeterd.geo import SiloGrid
from symeterd.layers import MapLayers, TiledLayer
from symeterd.messages import Event
from symeterd.pipeline.elevation import TILE_CELLS
from symeterd.timebase import MonotonicClock
from tests.conftest import ROOT

pytestmark = pytest.mark.hil

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
USERS = {"t1": "pw-one", "t2": "pw-two", "t3": "pw-three", "rogue": "pw-rogue"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Broker:
    """A mosquitto process with a password file and on-disk persistence, restartable on its port."""

    def __init__(self, tmp: Path):
        self.tmp, self.port = tmp, _free_port()
        pw = tmp / "passwd"
        for i, (user, password) in enumerate(USERS.items()):
            subprocess.run(["mosquitto_passwd", *(["-c"] if i == 0 else []), "-b", str(pw), user, password],
                           check=True, capture_output=True)
        pw.chmod(0o600)
        (tmp / "db").mkdir()
        self.conf = tmp / "mosquitto.conf"
        acl = ROOT / "packaging" / "mosquitto" / "symeter.acl"  # the shipped ACL: each user under its own name
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous false\npassword_file {pw}\n"
                             f"acl_file {acl}\n"
                             f"persistence true\npersistence_location {tmp / 'db'}/\nautosave_interval 60\n"
                             f"user {getpass.getuser()}\nlog_dest file {tmp / 'mosquitto.log'}\n")
        self.proc: subprocess.Popen | None = None

    async def start(self) -> None:
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        for _ in range(200):
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), 0.1):
                return
            assert self.proc.poll() is None, self.proc.stderr.read().decode()
            await asyncio.sleep(0.02)
        raise AssertionError("mosquitto did not listen")

    def stop(self) -> None:
        """SIGTERM: mosquitto writes its persistence file (sessions, queued and retained messages)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(10)
        self.proc = None


@pytest.fixture
async def broker(tmp_path):
    b = Broker(tmp_path)
    await b.start()
    yield b
    b.stop()


def _cfg(tmp: Path, port: int, tractor: str, password: str | None = None) -> Config:
    pw = tmp / f"{tractor}.password"
    pw.write_text((password or USERS[tractor]) + "\n")
    # a small silo: 2 x 2 tiles of 32 cells
    return Config().replace(silo=dict(length_m=4.0, width_m=3.0, cell_m=0.1, margin_m=1.0, wall_thickness_m=0.2),
                            fleet=dict(enabled=True, tractor=tractor, broker_port=port, password_file=str(pw),
                                       publish_s=0.2, reconnect_max_s=0.3, keepalive_s=5))


class Tractor:
    """A link fed with hand-made map layers (the tiles a mapper would publish)."""

    def __init__(self, cfg: Config, name: str):
        self.grid = SiloGrid.from_config(cfg.silo)
        sh = (self.grid.nu, self.grid.nv)
        self.h = np.full(sh, np.nan, np.float32)
        self.var = np.full(sh, np.nan, np.float32)
        self.last = np.zeros(sh, np.int64)
        self.passes = np.zeros(sh, np.int16)
        self.clock = MonotonicClock()
        self.events: list[Event] = []
        self.link = FleetLink(cfg, self.clock, lambda *a, **k: self.events.append(a), self.snapshot,
                              lambda: "2026-12-22T08:00:00+00:00")
        self.task: asyncio.Task | None = None

    def snapshot(self):
        layers = {"height_m": self.h, "variance_m2": self.var, "last_seen_ns": self.last, "passes": self.passes}
        tiled = {k: TiledLayer.from_array(a.copy(), TILE_CELLS, np.nan if a.dtype.kind == "f" else 0)
                 for k, a in layers.items()}
        return types.SimpleNamespace(layers=MapLayers(tiled), pose=None)

    def see(self, rows: slice, cols: slice, height_m: float) -> None:
        self.h[rows, cols], self.var[rows, cols] = height_m, 1e-4
        self.last[rows, cols] = self.clock.now_ns()

    def start(self) -> None:
        self.task = asyncio.get_running_loop().create_task(self.link.run())

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task


async def until(cond, what: str, timeout_s: float = 10.0) -> None:
    """Poll a condition (a bound on waiting, not a timing assertion)."""
    for _ in range(int(timeout_s / 0.02)):
        if cond():
            return
        await asyncio.sleep(0.02)
    raise AssertionError(f"not reached: {what}")


async def test_two_tractors_a_broker_restart_and_a_late_joiner(broker, tmp_path):
    a, b = Tractor(_cfg(tmp_path, broker.port, "t1"), "t1"), Tractor(_cfg(tmp_path, broker.port, "t2"), "t2")
    try:
        a.start(), b.start()
        await until(lambda: a.link.connected and b.link.connected, "both connected")
        a.see(slice(0, 20), slice(0, 20), 1.00)
        a.passes[0:10, 0:10] = 2
        b.see(slice(10, 30), slice(5, 30), 1.02)  # overlaps a's cells: consistent, fused
        b.passes[5:15, 0:10] = 1  # b's own tyres on some of a's cells
        await a.link.publish_round(), await b.link.publish_round()
        await until(lambda: not a.link.outbox and not b.link.outbox, "outboxes acknowledged")
        await until(lambda: views_equal(a.link.fleet.view(), b.link.fleet.view()), "the same merged map")
        v = a.link.fleet.view()
        assert v["passes"][7, 5] == 3 and v["passes"][2, 2] == 2 and v["passes"][12, 5] == 1
        assert 1.00 < v["height_m"][15, 10] < 1.02 and v["height_m"][25, 20] == np.float32(1.02)
        assert a.link.fleet.contributions() == {"t1": 200, "t2": 100}

        # the broker goes down; t1 keeps mapping and packing, its changes wait in the outbox
        broker.stop()
        await until(lambda: not a.link.connected and not b.link.connected, "both see the link down")
        a.passes[0:10, 0:10] = 5
        a.see(slice(40, 52), slice(32, 34), 1.50)  # a tile nobody had
        assert await a.link.publish_round() == 2
        assert a.link.outbox  # nothing can be acknowledged now
        await broker.start()
        await until(lambda: not a.link.outbox, "t1's changes sent after the restart")
        await until(lambda: views_equal(a.link.fleet.view(), b.link.fleet.view()), "the same map again")
        v = b.link.fleet.view()
        assert v["passes"][2, 2] == 5 and v["passes"][7, 5] == 6 and v["height_m"][45, 33] == np.float32(1.5)
        assert a.link.counts["connects"] == 2 and b.link.counts["connects"] == 2

        # t2's connection drops (the same run goes on); t1 packs on; the broker restarts meanwhile:
        # what the broker queued for t2's persistent session survives the restart, and t2 takes
        # every retained tile again on its reconnect (retain handling 0: duplicates, harmless)
        await b.stop()
        merged, duplicates = b.link.counts["tiles_merged"], b.link.counts["tiles_duplicate"]
        a.passes[0:5, 0:5] = 6
        await a.link.publish_round()
        await until(lambda: not a.link.outbox, "sent while t2 is away")
        broker.stop()
        await broker.start()
        b.start()
        await until(lambda: views_equal(a.link.fleet.view(), b.link.fleet.view()), "t2 got what it missed")
        assert b.link.fleet.view()["passes"][1, 1] == 6
        assert b.link.counts["tiles_merged"] == merged + 1 and b.link.counts["tiles_duplicate"] > duplicates

        # t2 away (its daemon stopped); t1 goes on; t2's next run starts from the retained tiles
        await b.stop()
        a.passes[0:5, 0:5] = 7
        await a.link.publish_round()
        await until(lambda: not a.link.outbox, "sent while t2 is away")
        b2 = Tractor(_cfg(tmp_path, broker.port, "t2"), "t2")  # a new run: its fleet map starts empty
        b2.h, b2.var, b2.last, b2.passes = b.h, b.var, b.last, b.passes
        b2.start()
        await b2.link.publish_round()
        await until(lambda: views_equal(a.link.fleet.view(), b2.link.fleet.view()), "t2's new run caught up")

        # a late joiner: nothing of its own, everything from the retained tiles
        c = Tractor(_cfg(tmp_path, broker.port, "t3"), "t3")
        c.start()
        await until(lambda: views_equal(a.link.fleet.view(), c.link.fleet.view()), "the late joiner caught up")
        assert c.link.fleet.view()["passes"][1, 1] == 7 and c.link.members.by_name["t1"].state == "active"
        for t in (a, b2, c):
            assert t.link.counts["bad_payload"] == 0 and t.link.fleet.refused == 0
        # t3's heartbeat reaches t1 on its own round (catching up did not need it)
        await until(lambda: "t3" in a.link.members.by_name, "t1 hears the late joiner")
        assert a.link.members.by_name["t3"].state == "active"
        await c.stop()
        await until(lambda: a.link.members.by_name["t3"].state == "offline", "t3 signed off")
        await b2.stop()
    finally:
        await a.stop(), await b.stop()


async def test_a_wrong_password_is_refused_and_garbage_is_counted(broker, tmp_path):
    import aiomqtt

    bad = Tractor(_cfg(tmp_path, broker.port, "t1", password="not-it"), "t1")
    good = Tractor(_cfg(tmp_path, broker.port, "t2"), "t2")
    try:
        bad.start(), good.start()
        await until(lambda: good.link.connected and bad.link.counts["connect_failures"] >= 2, "one in, one out")
        assert not bad.link.connected
        assert [e[1] for e in bad.events] == ["link_down"]  # reported once, however many retries
        uid = good.link.uid
        async with aiomqtt.Client("127.0.0.1", broker.port, username="rogue", password=USERS["rogue"],
                                  protocol=aiomqtt.ProtocolVersion.V5) as rogue:
            await rogue.publish(wire.tile_topic(uid, "rogue", "surface", 0), b"SFLT\x01garbage", qos=1)
            await rogue.publish(wire.tile_topic(uid, "rogue", "passes", 999), b"\x00" * 80, qos=1)
            await rogue.publish(wire.pose_topic(uid, "rogue"), b"nonsense", qos=1)
            # under another tractor's name: the ACL drops it at the broker
            forged = wire.encode_tile(TileDelta("t2", PASSES, 0, 2**40, 1, 2**40, passes=np.ones((32, 32), np.int32)),
                                      good.link.grid_digest)
            await rogue.publish(wire.tile_topic(uid, "t2", PASSES, 0), forged, qos=1)
            await rogue.publish(wire.tile_topic(uid, "rogue", PASSES, 1), forged, qos=1)  # the wrong name inside
        await until(lambda: good.link.counts["bad_payload"] == 4, "four bad payloads counted")
        assert good.link.counts["own_echo"] == 0  # the forged "t2" tile never reached t2
        assert [e for e in good.events if e[1] == "bad_payload"]  # reported once, as an event
        assert len(good.link.fleet.state) == 0
    finally:
        await bad.stop(), await good.stop()


async def test_the_daemon_shares_its_own_map_and_signs_off(broker, tmp_path):
    """The real daemon (its mapper's snapshot, its tasks) with [fleet] on, and a peer."""
    from symeterd.api import build_status
    from symeterd.fleet.link import utc_ms
    from symeterd.fleet_api import fleet_feeds
    from symeterd.resume import MapperCall
    from tests.unit.test_daemon_inprocess import Appliance

    app = Appliance(tmp_path)
    daemon = await app.build()
    fleet = _cfg(tmp_path, broker.port, "t1").fleet
    daemon.cfg = daemon.cfg.replace(fleet=fleet)  # the shipped silo: the peer's
    peer_cfg = Config().replace(fleet=_cfg(tmp_path, broker.port, "t2").fleet)
    peer = Tractor(peer_cfg, "t2")
    try:
        await daemon.start()
        peer.start()
        link = daemon.fleet_link
        assert link is not None and link.name == "t1"
        await until(lambda: link.connected and peer.link.connected, "daemon and peer connected")
        g, t = daemon.grid, app.clock.now_ns()
        cells = np.arange(40 * g.nv, 70 * g.nv)  # rows 40..69: two rows of tiles
        daemon.map_queue.put(MapperCall(lambda: daemon.mapper.elevation.assume_surface(cells, 1.25, 1e-4, t)))
        await daemon.drain()
        assert await link.publish_round() == 2 * link.fleet.ntv
        await until(lambda: not link.outbox, "the daemon's tiles acknowledged")
        await until(lambda: views_equal(link.fleet.view(), peer.link.fleet.view()), "the peer holds the daemon's map")
        v = peer.link.fleet.view()
        assert np.allclose(v["height_m"][40:70], 1.25, atol=5e-4) and np.isnan(v["height_m"][:40]).all()
        assert daemon.map_snapshot().layers["height_m"][40, 0] == np.float32(1.25)  # its own map untouched
        await until(lambda: "t2" in link.members.by_name, "the peer's membership")
        status = build_status(daemon)["fleet"]  # /api/status
        assert status["connected"] and status["active"] == ["t2"] and status["outbox"] == 0
        assert status["counts"]["published"] >= 2 * link.fleet.ntv and status["tractor"] == "t1"
        # the peer packs rows 0..9 and claims a lane: the daemon's fleet map, its guidance, its figures
        peer.passes[0:10, :] = 3
        await peer.link.publish_round()
        peer.link.outbox[wire.status_topic(peer.link.uid, "t2")] = (wire.encode_status(
            "t2", utc_ms(), lane_v_m=-1.5, lane_number=1, session=1), 0)  # as its guidance would claim
        peer.link._wake.set()
        await until(lambda: link.members.claimed_lanes() == {"t2": -1.5}, "the peer's lane claim")
        await until(lambda: link.fleet.contributions().get("t2") == 3 * 10 * g.nv, "the peer's passes merged")
        await link.publish_round()
        assert daemon.mapper.guide.others == ((-1.5, False),)  # to the guidance; t1 < t2: t1 keeps a clashing lane
        (feed,) = fleet_feeds(daemon, 0.5, 10**6).values()  # what the tablet's "all tractors" map encodes
        merged = feed._state.map_snapshot()
        assert (merged.layers["passes"][0:10] == 3).all() and (daemon.map_snapshot().layers["passes"][0:10] == 0).all()
        assert np.allclose(merged.layers["height_m"][40:70], 1.25, atol=5e-4)
        assert daemon.session.fleet_figures()["passes"]["t2"] == 3 * 10 * g.nv
        await daemon.shutdown()
        app.daemon = None  # shut down
        await until(lambda: getattr(peer.link.members.by_name.get("t1"), "state", None) == "offline",
                    "the daemon signed off")
    finally:
        await peer.stop()
        await app.close()


async def test_three_tractors_converge_past_a_full_broker_queue(tmp_path):
    """Three tractors, a broker whose queue for one client (max_queued_messages + the 20 in
    flight) is smaller than what each must receive: the catch-up of the retained tiles at a
    reconnect loses some for good (bench/fleet.py's 18 tiles with three tractors); the
    manifests in the heartbeats name them and the tractors take them again."""
    b = Broker(tmp_path)
    b.conf.write_text(b.conf.read_text() + "max_queued_messages 4\n")
    await b.start()
    silo = dict(length_m=12.0, width_m=6.0, cell_m=0.1, margin_m=1.0)  # 5 x 2 tiles of 32 cells
    trs = [Tractor(_cfg(tmp_path, b.port, n).replace(silo=silo), n) for n in ("t1", "t2", "t3")]
    rounds_on = True

    async def rounds() -> None:  # every tractor's publish rounds (each sends its status with its manifest)
        while rounds_on:
            for t in trs:
                await t.link.publish_round()
            await asyncio.sleep(0.2)

    def settled(passes_sum: int) -> bool:  # the same state everywhere, every outbox acknowledged
        if any(t.link.outbox or not t.link.connected for t in trs):
            return False
        if len({t.link.fleet.state.digest() for t in trs}) != 1 or len(trs[0].link.fleet.state) != 3 * 2 * n_tiles:
            return False
        return bool((trs[0].link.fleet.view()["passes"] == passes_sum).all())

    ticker = None
    n_tiles = trs[0].link.fleet.n_tiles
    try:
        for i, t in enumerate(trs):
            t.start()
            # each its own surface over the whole silo and its passes: every tile of both layers
            t.see(slice(0, None), slice(0, None), 1.0 + 0.01 * i)
            t.passes[:, :] = i + 1
        await until(lambda: all(t.link.connected for t in trs), "three connected")
        ticker = asyncio.get_running_loop().create_task(rounds())
        await until(lambda: settled(1 + 2 + 3), "the first exchange settled", 30)
        # the broker goes down while every tractor changes every tile; at the reconnect each
        # sends its 20 tiles and takes every retained tile again: 40 of the others' (besides the
        # live ones) for a queue of 4 + 20 in flight, shared with the live traffic
        b.stop()
        await until(lambda: not any(t.link.connected for t in trs), "three see the broker gone")
        for i, t in enumerate(trs):
            t.see(slice(0, None), slice(0, None), 1.1 + 0.01 * i)
            t.passes[:, :] = i + 2
        await asyncio.sleep(0.5)  # a round or two: the changes wait in the outboxes
        await b.start()
        await until(lambda: settled(2 + 3 + 4), "three states equal after the restart", 30)
        views = [t.link.fleet.view() for t in trs]
        assert all(views_equal(views[0], v) for v in views[1:])
        assert np.allclose(views[0]["height_m"][np.isfinite(views[0]["height_m"])], 1.11, atol=0.011)
        assert sum(t.link.counts["repair_buckets"] for t in trs) > 0  # the broker did drop some
    finally:
        rounds_on = False
        if ticker is not None:
            await ticker
        for t in trs:
            await t.stop()
        b.stop()
