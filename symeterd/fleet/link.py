"""The daemon's MQTT link to the other tractors of the silo (``[fleet]``, docs/fleet.md).

Every ``publish_s`` the link compares the newest map snapshot with what it last sent, tile by
tile, and queues the changed tiles (surface: a change beyond the cells' noise at once, its
refinements every ``refine_s``; passes exactly) in
its *outbox*: the newest payload per topic, kept until the broker acknowledged it (QoS 1
PUBACK). Its own tiles go into its fleet map as they went on the wire. What the others publish
is decoded, checked and merged into the same :class:`~symeterd.fleet.merge.FleetMap`, a view
of its own: the tractor's local map is never touched, so it works alone when the link drops.

The connection is MQTT 5 through aiomqtt (paho-mqtt underneath): a persistent session
(``clean_start`` off, a session expiry) with QoS 1 subscriptions, so the broker queues what
was published while this tractor was away; retained per-tile state, taken again at every
(re)connect (MQTT 5 "retain handling" 0: the broker's queue for an absent client is bounded, so
after a dropout the retained tiles are what is certain to hold everything); a last will marks the
tractor offline. The outbox makes a broker restart or a dropout lose nothing: what was not
acknowledged is sent again after the reconnect, newest content only.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import ssl
import time
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..geo import SiloGrid
from ..layers import BY_NAME, TiledLayer
from ..messages import Severity
from ..pipeline.elevation import TILE_CELLS
from . import wire
from .members import Members
from .merge import COMPACTION, PASSES, SURFACE, FleetMap, TileDelta

log = logging.getLogger(__name__)

_SURFACE_LAYERS = ("height_m", "variance_m2", "last_seen_ns")
_COMPACTION_LAYERS = ("layer_passes", "layer_thickness_m", "settlement_m")  # a snapshot's, when it has a compaction state
_PUBLISH_BATCH = 16  # QoS 1 publishes in flight at once (paho's default window is 20)
#: a bucket of another tractor's tiles taken again at most this often (daemon clock), and at
#: most this many buckets at once: each is a handful of retained tiles, well inside a broker's
#: queue for one client (Mosquitto's max_queued_messages, 1000 by default)
REPAIR_EVERY_S, REPAIR_BUCKETS = 5.0, 4


def _cancel_kept() -> None:
    """Raise the cancellation an awaited call swallowed: Python 3.11's ``asyncio.wait_for``
    (aiomqtt's timeouts) returns the result when it completes as the caller is cancelled, and
    a link being stopped would go on for ever."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


def utc_ms() -> int:
    return time.time_ns() // 1_000_000


def _tile_of(layer: Any, k: int, ntv: int, T: int, unknown) -> np.ndarray:
    """Tile ``k`` of a layer (a TiledLayer's tiles or an array), padded to T x T with ``unknown``."""
    if isinstance(layer, tuple):
        t = layer[k]
    else:
        u, v = divmod(k, ntv)
        t = np.asarray(layer)[u * T:(u + 1) * T, v * T:(v + 1) * T]
    if t.shape != (T, T):
        t = np.pad(t, ((0, T - t.shape[0]), (0, T - t.shape[1])), constant_values=unknown)
    return t


def _tile_objects(layer: Any) -> tuple | None:
    # the tiles themselves, held until the next round: an id alone could be reused by a new
    # tile once the old one is freed, and a changed tile would look unchanged
    return layer.tiles if isinstance(layer, TiledLayer) else None


class TileDiff:
    """What this tractor last sent, per tile, and the rule for sending a tile again (pure: the
    link runs it in a worker thread)."""

    #: a cell whose estimate moved by more than this many of its sent sigmas (and the deadband)
    #: changed beyond its noise: a real change of the surface, sent at the next round
    CHANGE_SIGMAS = 3.0
    #: a changed surface or compaction tile goes at most every this many rounds (4 s at the default publish_s):
    #: the cells under the tyres change every round; half of those sends carried nothing the
    #: others' guidance or tablet needed sooner (docs/fleet.md, "The link's load")
    CHANGE_ROUNDS = 2

    def __init__(self, source: str, epoch: int, nu: int, nv: int, grid_digest: int, deadband_m: float,
                 refine_rounds: int = 1, tile: int = TILE_CELLS):
        self.source, self.epoch, self.grid_digest = source, int(epoch), int(grid_digest)
        self.tile, self.deadband_m, self.refine_rounds = int(tile), float(deadband_m), max(1, int(refine_rounds))
        self._pending: set[int] = set()  # surface tiles with a refinement not sent yet
        self._sent_seq: dict[int, int] = {}  # surface tile -> the round it was last sent in
        self._comp_pending: set[int] = set()  # compaction tiles likewise
        self._comp_sent_seq: dict[int, int] = {}
        self.ntu, self.ntv = -(-nu // self.tile), -(-nv // self.tile)
        self.seq = 0
        self.sent: dict[tuple[str, int], TileDelta] = {}
        self._tiles_seen: dict[str, tuple] = {}  # per layer: the TiledLayer's tile objects last looked at

    def _changed_candidates(self, layers) -> tuple[set[int], set[int], set[int]]:
        """Tiles that may have changed: a TiledLayer's new tile objects; every tile otherwise
        (none of the compaction layers when the snapshot has none)."""
        out, carried = [], set(layers)  # the names (``in`` on a MapLayers would assemble the layer)
        for names in (_SURFACE_LAYERS, ("passes",), _COMPACTION_LAYERS):
            if not carried.issuperset(names):
                out.append(set())
                continue
            ks: set[int] = set()
            for name in names:
                ids = _tile_objects(layers.source(name))
                old = self._tiles_seen.get(name)
                if ids is None or old is None or len(old) != len(ids):
                    ks |= set(range(self.ntu * self.ntv))
                else:
                    ks |= {k for k, (a, b) in enumerate(zip(ids, old)) if a is not b}
                self._tiles_seen[name] = ids
            out.append(ks)
        return out[0], out[1], out[2]

    def collect(self, layers, offset_ms: int, session: int) -> list[tuple[TileDelta, bytes]]:
        """The tiles to send (deltas as they read after the wire, and their payloads) from a
        snapshot's layers; ``offset_ms``: UTC ms minus the daemon clock's ms (the observation
        times go out in UTC, common to the tractors); ``session``: the session key."""
        surf, pas, comp = self._changed_candidates(layers)
        self.seq += 1
        T, ntv = self.tile, self.ntv
        out: list[tuple[TileDelta, bytes]] = []
        carried = set(layers)
        src = {n: layers.source(n) for n in (*_SURFACE_LAYERS, "passes", *_COMPACTION_LAYERS) if n in carried}
        src = {n: a.tiles if isinstance(a, TiledLayer) else a for n, a in src.items()}  # one tuple per layer
        for k in sorted(surf | self._pending):
            h, var, last = (_tile_of(src[n], k, ntv, T, BY_NAME[n].unknown) for n in _SURFACE_LAYERS)
            seen = np.where(last > 0, last // 1_000_000 + offset_ms, 0).astype(np.int64)
            d = TileDelta(self.source, SURFACE, k, self.epoch, self.seq, session, height_m=h, variance_m2=var,
                          seen_ms=seen)
            kind = self._surface_change(k, d)
            if kind == "change" and (SURFACE, k) in self.sent and \
                    self.seq - self._sent_seq.get(k, -self.CHANGE_ROUNDS) < self.CHANGE_ROUNDS:
                self._pending.add(k)  # sent at its next round allowed
                continue
            if kind == "refine" and self.seq - self._sent_seq.get(k, -self.refine_rounds) < self.refine_rounds:
                self._pending.add(k)  # looked at again every round until it is sent
                continue
            self._pending.discard(k)
            if kind is not None:
                self._sent_seq[k] = self.seq
                out.append(self._sent(d))
        for k in sorted(pas):
            p = _tile_of(src["passes"], k, ntv, T, 0).astype(np.int32)
            prev = self.sent.get((PASSES, k))
            if (prev is None and not p.any()) or (prev is not None and prev.session == session
                                                  and np.array_equal(prev.passes, p)):
                continue
            out.append(self._sent(TileDelta(self.source, PASSES, k, self.epoch, self.seq, session, passes=p)))
        for k in sorted(comp | self._comp_pending):
            lp, th, st = (_tile_of(src[n], k, ntv, T, BY_NAME[n].unknown) for n in _COMPACTION_LAYERS)
            d = TileDelta(self.source, COMPACTION, k, self.epoch, self.seq, session, layer_passes=lp.astype(np.int32),
                          thickness_m=th, settlement_m=st)
            kind = self._compaction_change(d)
            if kind == "change" and (COMPACTION, k) in self.sent and \
                    self.seq - self._comp_sent_seq.get(k, -self.CHANGE_ROUNDS) < self.CHANGE_ROUNDS:
                self._comp_pending.add(k)  # a layer pass under the tyres: as a changed surface tile
                continue
            if kind == "refine" and self.seq - self._comp_sent_seq.get(k, -self.refine_rounds) < self.refine_rounds:
                self._comp_pending.add(k)  # as a surface tile's refinement: looked at every round until sent
                continue
            self._comp_pending.discard(k)
            if kind is not None:
                self._comp_sent_seq[k] = self.seq
                out.append(self._sent(d))
        return out

    def _compaction_change(self, d: TileDelta) -> str | None:
        """``"change"``: a layer pass count changed, a cell's layer went (or a new session): sent
        at once. ``"refine"``: cells' layers newly known, or a thickness or settlement moved beyond the deadband:
        sent at most every ``refine_rounds``, like a surface tile's refinement (these follow the
        surface under the tyres every round; bench/fleet.py's first minutes sent more
        compaction tiles than surface tiles, a third of the link's bytes). None: nothing."""
        prev = self.sent.get((COMPACTION, d.tile))
        if prev is None:
            return "change" if (d.layer_passes.any() or np.isfinite(d.thickness_m).any()) else None
        if prev.session != d.session or not np.array_equal(prev.layer_passes, d.layer_passes):
            return "change"
        moved = False
        for a, b in ((d.thickness_m, prev.thickness_m), (d.settlement_m, prev.settlement_m)):
            now, before = np.isfinite(a), np.isfinite(b)
            if (before & ~now).any():  # a layer went (a cut, a reset): at once
                return "change"
            both = now & before
            moved |= bool((now & ~before).any())  # cells newly known: a refinement, as for the surface
            moved |= bool((np.abs(a[both].astype(np.float64) - b[both]) > max(self.deadband_m, 0.001)).any())
        return "refine" if moved else None

    def _surface_change(self, k: int, d: TileDelta) -> str | None:
        """``"change"``: a cell moved beyond its noise (and the deadband), or was lost: sent at
        once. ``"refine"``: cells newly seen, moved beyond the deadband within their noise, or
        a variance changed twofold: sent at most every ``refine_rounds``. None: nothing to send."""
        prev = self.sent.get((SURFACE, k))
        known = np.isfinite(d.height_m)
        if prev is None:
            return "change" if known.any() else None
        known_prev = np.isfinite(prev.height_m)
        if (known_prev & ~known).any():
            return "change"
        both = known & known_prev
        dh = np.abs(d.height_m[both].astype(np.float64) - prev.height_m[both])
        sigma = np.sqrt(prev.variance_m2[both].astype(np.float64))
        if (dh > np.maximum(self.deadband_m, self.CHANGE_SIGMAS * np.nan_to_num(sigma, nan=0.0))).any():
            return "change"
        if (known & ~known_prev).any() or (dh > self.deadband_m).any():
            return "refine"
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.abs(np.log2(d.variance_m2[both].astype(np.float64) / prev.variance_m2[both]))
        return "refine" if (np.nan_to_num(ratio, nan=math.inf) >= 1.0).any() else None

    def _sent(self, d: TileDelta) -> tuple[TileDelta, bytes]:
        buf = wire.encode_tile(d, self.grid_digest)
        q = wire.decode_tile(buf)  # what the others will hold
        self.sent[(d.layer, d.tile)] = q
        return q, buf


class FleetLink:
    """One tractor's link. ``snapshot()``: the newest MapSnapshot (or None); ``session_utc()``:
    the running session's start (ISO UTC) or None; ``event``: the daemon's event sink."""

    def __init__(self, cfg, clock, event: Callable[..., None], snapshot: Callable[[], Any],
                 session_utc: Callable[[], str | None] = lambda: None, *, epoch_ms: int | None = None,
                 others_lanes: Callable[[tuple], None] | None = None, driver: Callable[[], str | None] = lambda: None):
        fc = self.fc = cfg.fleet
        self.clock, self.event, self.snapshot, self.session_utc = clock, event, snapshot, session_utc
        self.others_lanes, self.driver = others_lanes, driver  # -> the guidance: lanes the others are on
        self.name = fc.tractor
        self.uid = fc.silo_uid or wire.silo_uid(cfg.silo)
        grid = SiloGrid.from_config(cfg.silo)
        self.grid_digest = wire.grid_digest(grid)
        self.grid = grid
        self.fleet = FleetMap(grid.nu, grid.nv, TILE_CELLS, cfg.mapping.k_sigma, cfg.mapping.process_noise_m2_per_s,
                              target_passes=cfg.compaction.target_passes, max_layer_m=cfg.compaction.max_layer_m)
        self.epoch = int(epoch_ms if epoch_ms is not None else utc_ms())
        self.diff = TileDiff(self.name, self.epoch, grid.nu, grid.nv, self.grid_digest, fc.height_deadband_mm / 1000.0,
                             math.ceil(fc.refine_s / fc.publish_s - 1e-9))
        self.outbox: dict[str, tuple[bytes, int]] = {}  # topic -> (payload, qos): newest only, until acknowledged
        self.acked: dict[tuple[str, int], int] = {}  # (layer, tile) -> seq of its newest payload the broker holds
        self._manifests: dict[str, tuple[int, bytes]] = {}  # source -> (epoch, manifest) of its last status
        self._repair_due: dict[tuple[str, int], int] = {}  # (source, bucket) -> daemon ns before which not again
        self._repair: dict[tuple[str, int], None] = {}  # (source, bucket) to take again, in order
        self.counts: collections.Counter = collections.Counter()
        self.connected = False
        self.members = Members(int(fc.member_expiry_s * 1000))
        self._wake = asyncio.Event()
        self._reported: set[tuple[str, str]] = set()  # (source, problem) already reported as an event
        self._last_pose_t: int | None = None
        self._down_reported = False
        self._password = Path(fc.password_file).read_text(encoding="utf-8").splitlines()[0].strip() \
            if fc.password_file else None

    # ------------------------------------------------------------------ publishing

    def session_key(self) -> int:
        text = self.session_utc()
        if not text:
            return 0
        try:
            return int(datetime.fromisoformat(text).timestamp() * 1000)
        except ValueError:
            return 0

    async def publish_round(self) -> int:
        """Queue the tiles changed since the last round (and the pose); returns how many tiles."""
        snap = self.snapshot()
        if snap is None:
            return 0
        offset_ms = utc_ms() - self.clock.now_ns() // 1_000_000
        found = await asyncio.to_thread(self.diff.collect, snap.layers, offset_ms, self.session_key())
        for d, buf in found:
            self.fleet.apply(d)
            self.outbox[wire.tile_topic(self.uid, self.name, d.layer, d.tile)] = (buf, 1)
        pose = snap.pose
        if pose is not None and pose.t_ns != self._last_pose_t:
            self._last_pose_t = pose.t_ns
            w, x, y, z = (float(c) for c in pose.quat_wxyz)
            yaw_deg = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
            std_h = float(np.hypot(*pose.pos_std_m[:2]))
            buf = wire.encode_pose(self.name, pose.t_ns // 1_000_000 + offset_ms, pose.position_m, yaw_deg, std_h,
                                   int(pose.fix))  # FixType, an IntEnum
            self.outbox[wire.pose_topic(self.uid, self.name)] = (buf, 0)
        self._status_round(snap, offset_ms)
        self.counts["tiles_queued"] += len(found)
        if self.outbox:
            self._wake.set()
        return len(found)

    def _status_round(self, snap, offset_ms: int) -> None:
        """The status heartbeat (QoS 0, retained), stale members, the others' lanes to the guidance."""
        now_ms = self.clock.now_ns() // 1_000_000
        for source in self.members.expire(now_ms):
            self.event("fleet", "member_stale", Severity.WARNING, f"Tractor {source} not heard from for "
                       f"{self.fc.member_expiry_s:g} s: shown greyed, its lane is free.", tractor=source)
        guidance = getattr(getattr(snap, "compaction", None), "guidance", None)
        lane = guidance.get("lane") if isinstance(guidance, dict) else None
        mine = self.fleet.contributions().get(self.name)
        session = self.session_key()
        self.outbox[wire.status_topic(self.uid, self.name)] = (wire.encode_status(
            self.name, now_ms + offset_ms, session=session, driver=self.driver(), passes=mine, mapping=bool(session),
            lane_v_m=float(lane["v_m"]) if lane else None, lane_number=int(lane["number"]) if lane else None,
            epoch=self.epoch, manifest=wire.manifest(self.acked, self.fleet.n_tiles)), 0)
        if self.others_lanes is not None:
            self.others_lanes(self.lanes_of_others())

    def lanes_of_others(self) -> tuple[tuple[float, bool], ...]:
        """(v_m, keeps) of the lanes the other active tractors claim, or drive on when they claim
        none (their pose across the silo); ``keeps``: on a clash that tractor keeps the lane (the
        first name: both sides decide the same)."""
        out = []
        claimed = self.members.claimed_lanes()
        for name in self.members.active():
            m = self.members.by_name[name]
            if name in claimed:
                v = claimed[name]
            elif m.pose is not None:
                v = float(self.grid.site_to_silo(np.asarray(m.pose["enu_m"][:2]))[1])
            else:
                continue
            out.append((round(v, 3), name < self.name))
        return tuple(out)

    async def _sender(self, client) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            if self._repair:
                await self._take_again(client)
            while self.outbox:
                if self._repair:  # between batches too: a long outbox must not hold a repair back
                    await self._take_again(client)
                batch = list(self.outbox.items())[:_PUBLISH_BATCH]
                await asyncio.gather(*(client.publish(t, p, qos=q, retain=True) for t, (p, q) in batch))
                _cancel_kept()
                for t, item in batch:
                    if self.outbox.get(t) is item:  # not replaced by newer content meanwhile
                        del self.outbox[t]
                    parsed = wire.parse_topic(self.uid, t)
                    if parsed is not None and parsed[0] == "tiles":  # held by the broker now: in the manifest
                        self.acked[(parsed[2], parsed[3])] = wire.peek_version(item[0])[1]
                    if parsed is not None:  # what the bytes are (docs/fleet.md, "The link's load")
                        self.counts[f"bytes_{parsed[2] or parsed[0]}"] += len(item[0]) + len(t)
                self.counts["published"] += len(batch)
                self.counts["bytes_published"] += sum(len(p) for _, (p, _) in batch)

    # ------------------------------------------------------------------ receiving

    def _report(self, source: str, problem: str, message: str) -> None:
        self.counts[problem] += 1
        if (source, problem) not in self._reported:  # once per source and problem: counted after that
            self._reported.add((source, problem))
            self.event("fleet", problem, Severity.WARNING, message, tractor=source)

    def receive(self, topic: str, payload: bytes) -> bool:
        """One message of the silo's topics (True: merged or kept)."""
        parsed = wire.parse_topic(self.uid, topic)
        if parsed is None:
            self.counts["foreign_topic"] += 1
            return False
        kind, source, layer, tile = parsed
        if source == self.name:
            self.counts["own_echo"] += 1  # our own tiles are merged as they are sent
            return False
        try:
            if kind == "tiles":
                if not payload:  # a retained tile cleared on the broker
                    return False
                if wire.peek_grid(payload) != self.grid_digest:
                    self._report(source, "grid_mismatch", f"Tractor {source} maps this silo on other cells "
                                 "([silo] differs): its tiles are not merged.")
                    return False
                d = wire.decode_tile(payload)
                if (d.source, d.layer, d.tile) != (source, layer, tile):
                    raise wire.WireError(f"the payload is {d.source}/{d.layer}/{d.tile}, the topic {topic}")
                taken = self.fleet.apply(d)
                self.counts["tiles_merged" if taken else "tiles_duplicate"] += 1
                return taken
            if kind == "pose":
                pose = wire.decode_pose(payload)
                self._member(source, self.members.pose, pose, pose["utc_ms"])
            elif kind == "status":
                st = wire.decode_status(payload)
                self._member(source, self.members.status, st, st["utc_ms"])
                if "manifest" in st and "epoch" in st:
                    self._compare_manifest(source, st["epoch"], st["manifest"])
            else:
                m = wire.decode_member(payload)
                self._member(source, self.members.signed, m, m["utc_ms"])
            return True
        except wire.WireError as exc:
            self._report(source, "bad_payload", f"A message from tractor {source} was not understood ({exc}); "
                         "it was dropped.")
            return False
        except Exception as exc:  # a bug must not tear the link down (a retained message would come again)
            log.exception("fleet message on %s", topic)
            self._report(source, "receive_error", f"A message from tractor {source} could not be merged "
                         f"({type(exc).__name__}: {exc}); it was dropped.")
            return False

    def held_manifest(self, source: str, epoch: int) -> bytes:
        """The manifest of the tiles of ``source``'s run ``epoch`` that this tractor holds."""
        seqs = {(d.layer, d.tile): d.seq for d in self.fleet.state if d.source == source and d.epoch == epoch}
        return wire.manifest(seqs, self.fleet.n_tiles)

    def _compare_manifest(self, source: str, epoch: int, theirs: bytes) -> None:
        """Repair: a bucket of ``source``'s tiles that it has not changed since its last status
        and that this tractor holds otherwise is taken again from the broker's retained tiles.
        Whatever the broker dropped (its queue for one client is bounded: a catch-up of every
        retained tile at a reconnect, a receiver that fell behind) is found this way and
        fetched, so the tractors' states become equal without a reset (docs/fleet.md, "Repair")."""
        prev = self._manifests.get(source)
        self._manifests[source] = (epoch, theirs)
        if prev is None or prev[0] != epoch:
            return
        B = wire.MANIFEST_BUCKETS
        steady = [b for b in range(B) if theirs[4 * b:4 * b + 4] == prev[1][4 * b:4 * b + 4]]
        if not steady:
            return
        mine = self.held_manifest(source, epoch)
        now = self.clock.now_ns()
        for b in steady:
            if mine[4 * b:4 * b + 4] != theirs[4 * b:4 * b + 4] and now >= self._repair_due.get((source, b), 0):
                self._repair[(source, b)] = None
        if self._repair:
            self._wake.set()

    async def _take_again(self, client) -> None:
        """Subscribe to the tiles of a few buckets to be repaired (retain handling 0: their
        retained payloads come again), then drop those subscriptions (the silo's one stays)."""
        from paho.mqtt.subscribeoptions import SubscribeOptions

        now = self.clock.now_ns()
        picked = list(self._repair)[:REPAIR_BUCKETS]
        filters = []
        for source, b in picked:
            del self._repair[(source, b)]
            self._repair_due[(source, b)] = now + int(REPAIR_EVERY_S * 1e9)
            filters += [f"{wire.silo_topic(self.uid)}/tiles/{source}/+/{k}"
                        for k in wire.bucket_tiles(b, self.fleet.n_tiles)]
        if not filters:
            return
        opts = SubscribeOptions(qos=1, noLocal=True, retainHandling=0)
        await client.subscribe([(f, opts) for f in filters])
        _cancel_kept()
        await client.unsubscribe(filters)
        _cancel_kept()
        self.counts["repair_buckets"] += len(picked)
        if self._repair:
            self._wake.set()

    def _member(self, source: str, take: Callable[..., str | None], payload: dict, utc: int) -> None:
        """A member's message, heard as old as it says (a retained one of a tractor gone long
        ago is not a sign of life); its joining or leaving is a ``fleet`` event."""
        now_ms = self.clock.now_ns() // 1_000_000
        change = take(source, payload, now_ms - max(0, utc_ms() - int(utc)), now_ms)
        if change == "joined":
            self.event("fleet", "member_joined", Severity.INFO, f"Tractor {source} packs this silo too.", tractor=source)
        elif change == "left":
            self.event("fleet", "member_left", Severity.INFO, f"Tractor {source} left the silo.", tractor=source)

    async def _receiver(self, client) -> None:
        async for msg in client.messages:
            self.receive(str(msg.topic), bytes(msg.payload) if msg.payload is not None else b"")

    # ------------------------------------------------------------------ the connection

    def _client(self):
        import aiomqtt
        from paho.mqtt.packettypes import PacketTypes
        from paho.mqtt.properties import Properties

        fc = self.fc
        props = Properties(PacketTypes.CONNECT)
        props.SessionExpiryInterval = int(fc.session_expiry_s)
        will = aiomqtt.Will(wire.member_topic(self.uid, self.name),
                            wire.encode_member(self.name, "offline", self.epoch, self.session_key(), utc_ms()),
                            qos=1, retain=True)
        tls = ssl.create_default_context(cafile=fc.tls_ca_file) if fc.tls_ca_file else None
        client = aiomqtt.Client(fc.broker_host, fc.broker_port, username=fc.username or self.name,
                                password=self._password, identifier=f"symeter-{self.uid}-{self.name}",
                                protocol=aiomqtt.ProtocolVersion.V5, clean_start=False, properties=props, will=will,
                                keepalive=int(fc.keepalive_s), timeout=10.0, tls_context=tls)
        # a batch in flight is _PUBLISH_BATCH calls by design: aiomqtt warns beyond 10 (2.5: an attribute)
        client.pending_calls_threshold = 2 * _PUBLISH_BATCH
        return client

    async def run(self) -> None:
        """Connect, exchange, reconnect with back-off; forever (cancel to stop)."""
        import aiomqtt
        from paho.mqtt.subscribeoptions import SubscribeOptions

        backoff = 0.2
        while True:
            try:
                async with self._client() as client:
                    self.connected, backoff, self._down_reported = True, 0.2, False
                    self.counts["connects"] += 1
                    self.event("fleet", "link_up", Severity.INFO,
                               f"Fleet link to {self.fc.broker_host}:{self.fc.broker_port} up (silo {self.uid}).")
                    # every (re)subscription takes every retained tile again (retain handling 0):
                    # what the persistent session queued is not enough, the broker drops queued
                    # messages beyond its max_queued_messages (1000 by default: under a minute of
                    # one tractor's tiles) and bench/fleet.py found a 45 s dropout losing tiles
                    # for good; duplicates are harmless (merge.py), the newest tile per topic is all
                    opts = SubscribeOptions(qos=1, noLocal=True, retainHandling=0)
                    await client.subscribe(wire.silo_topic(self.uid) + "/#", options=opts)
                    await client.publish(wire.member_topic(self.uid, self.name),
                                         wire.encode_member(self.name, "online", self.epoch, self.session_key(),
                                                            utc_ms()), qos=1, retain=True)
                    self._wake.set()  # what waited in the outbox goes now
                    tasks = [asyncio.create_task(self._sender(client)), asyncio.create_task(self._receiver(client))]
                    try:
                        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
                        for t in done:
                            t.result()  # raises the connection's error
                    except asyncio.CancelledError:  # the daemon stops: sign off (the will is for a lost link)
                        with contextlib.suppress(Exception):
                            await client.publish(wire.member_topic(self.uid, self.name), wire.encode_member(
                                self.name, "offline", self.epoch, self.session_key(), utc_ms()), qos=1, retain=True,
                                timeout=1.0)
                        raise
                    finally:
                        for t in tasks:
                            t.cancel()
                        await asyncio.gather(*tasks, return_exceptions=True)
            except aiomqtt.MqttError as exc:
                if self.connected or not self._down_reported:  # once per outage, not per retry
                    self._down_reported = True
                    self.event("fleet", "link_down", Severity.WARNING,
                               f"Fleet link to {self.fc.broker_host}:{self.fc.broker_port} down ({exc}); mapping "
                               "goes on alone, the changes wait to be sent.")
                self.counts["connect_failures" if not self.connected else "disconnects"] += 1
            finally:
                self.connected = False
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.fc.reconnect_max_s)

    # ------------------------------------------------------------------ status

    def session_figures(self) -> dict:
        """Each tractor's share of the session's passes, for the results row and the report."""
        shares = self.fleet.contributions()
        total = sum(shares.values())
        return {"tractor": self.name, "silo_uid": self.uid, "tractors": sorted({*shares, self.name}),
                "passes": shares, "share": {k: round(v / total, 4) for k, v in shares.items()} if total else {}}

    def status(self) -> dict:
        return {"tractor": self.name, "silo_uid": self.uid, "connected": self.connected,
                "broker": f"{self.fc.broker_host}:{self.fc.broker_port}", "outbox": len(self.outbox),
                "members": self.members.as_dict(self.clock.now_ns() // 1_000_000),
                "active": self.members.active(), "contributions": self.fleet.contributions(),
                "state_digest": self.fleet.state.digest(), "deltas_held": len(self.fleet.state),
                "counts": dict(self.counts)}


def daemon_tasks(daemon) -> list[asyncio.Task]:
    """The link's tasks for the daemon (none with ``[fleet] enabled = false``); the link is
    ``daemon.fleet_link``."""
    from ..workers import every, supervise

    cfg = daemon.cfg
    daemon.fleet_link = None
    if not cfg.fleet.enabled:
        return []
    try:
        guide = daemon.mapper.guide

        def others_lanes(lanes: tuple) -> None:  # read by the mapping thread: one tuple, replaced whole
            if guide is not None:
                guide.others = lanes

        link = daemon.fleet_link = FleetLink(cfg, daemon.clock, daemon.event, daemon.map_snapshot,
                                             lambda: daemon.session.started_utc, others_lanes=others_lanes,
                                             driver=lambda: daemon.session.driver or None)
    except (OSError, UnicodeDecodeError, IndexError) as exc:  # the password file went since check-config
        daemon.event("fleet", "link_off", Severity.ERROR, f"Fleet link off: fleet.password_file "
                     f"{cfg.fleet.password_file!r} cannot be read ({exc}); this tractor maps alone.")
        return []
    daemon.session.fleet_figures = link.session_figures
    spawn = asyncio.get_running_loop().create_task
    return [spawn(supervise("fleet", link.run, daemon.clock, daemon.event), name="fleet link"),
            spawn(every(cfg.fleet.publish_s, link.publish_round, daemon.clock, daemon.event), name="fleet publish")]


__all__ = ["FleetLink", "TileDiff", "daemon_tasks"]
