"""The fleet's bytes and topics: tile deltas, poses and membership of the tractors of one silo.

docs/fleet.md has the layout and the reasons. Tiles are the map's own (``TILE_CELLS`` cells,
row-major over the grid, as :class:`symeterd.layers.TiledLayer` cuts them), at full
resolution: the fleet map is merged cell for cell with the same grid on every tractor
(``grid_digest`` refuses a tile cut from another grid).

Tile payload (little-endian)::

    0  4  magic b"SFLT"
    4  1  version (1)
    5  1  layer: 1 surface, 2 passes, 3 compaction
    6  2  tile side T (cells)
    8  4  tile index
    12 4  grid digest (CRC-32 of the grid's cells: nu, nv, cell_m, u0_m, v0_m)
    16 8  epoch (u64: the source's run, UTC ms at its start)
    24 8  seq (u64: +1 per publish round of the run)
    32 8  session (u64: the source's session, UTC ms at its start; 0 none)
    40 8  t_ref_ms (i64: UTC ms, the observation times' reference)
    48 1  n: length of the source's name, then n bytes of UTF-8
    .. zstd frame of the body, each array byte-shuffled (all low bytes, then the next, ...):
       surface: u16 n known cells, i32 ref_mm, ceil(T*T/8) bytes: the known cells' mask
                (row-major, most significant bit first), then for the n known cells in
                row-major order: n i16 height steps (mm; the first above ref_mm, each next
                from the one before), n u16 variance codes (2^((c - 40000)/32) m², c in
                38720..40512), n u32 observation times (units of 100 ms after t_ref_ms)
       passes:  T*T u16 passes (the source's own tyres, this session)
       compaction: T*T u16 layer passes (its own tyres on the cell's current layer), T*T u16
                loose thickness of the current layer (mm), T*T u16 its settlement (mm); 65535
                unknown

Decoded tiles are quantised (1 mm, 1/32 octave, 0.1 s; a cell is known with its height,
variance and time, or not at all): a tractor merges its own tiles as it sent them, so every
tractor holding the same deltas holds the same map, bit for bit. The quanta are far below what
the merge resolves (a height's sigma is millimetres, the variance only weighs, the time only
orders observations). Sending the known cells only, heights as steps from their neighbour and
the arrays byte-shuffled (the slowly varying high bytes together) is what zstd compresses
well (on the filling-day demo a surface tile is about a tenth smaller than as whole arrays
with unknown codes, bench/fleet_link.py).
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import re
import struct
import threading
import zlib

import numpy as np
import zstandard

from ..config import TRACTOR_NAME_RE
from .merge import COMPACTION, NEVER_MS, PASSES, SURFACE, TileDelta

MAGIC, POSE_MAGIC = b"SFLT", b"SPOS"
VERSION = 1
ROOT = "symeter/v1"
_LAYER_CODE = {SURFACE: 1, PASSES: 2, COMPACTION: 3}
_LAYER_OF = {v: k for k, v in _LAYER_CODE.items()}
_HEAD = struct.Struct("<4sBBHIIQQQqB")
_U16_NAN, _U32_NEVER = 65535, 0xFFFFFFFF
_VAR_ZERO, _VAR_STEPS = 40000, 32.0  # variance code: 1/32 octave, 2^0 at 40000
_VAR_LO, _VAR_HI = _VAR_ZERO - 40 * 32, _VAR_ZERO + 16 * 32  # 2^-40 to 2^16 m² (codes outside: not ours)
_H_SPAN_MM = 32767  # heights within a tile span at most this above its lowest (clipped; a silo is < 10 m)
TIME_UNIT_MS = 100  # observation times: 0.1 s (they only order the tractors' observations)
#: a tractor's name in topics and payloads: a topic level, no wildcards, short
NAME_RE = re.compile(TRACTOR_NAME_RE)
#: level 9: 2-9 % smaller tiles than the default 3 for a fraction of a millisecond each (docs/fleet.md);
#: one compressor per thread (a compressor is not safe to share between threads)
_ZSTD = threading.local()
MAX_PAYLOAD = 64 * 1024  # a tile's body is at most 8 T² bytes (8 KiB at T = 32); anything larger is not ours


class WireError(ValueError):
    """Bytes that are not a fleet payload this version understands (the reason says which check)."""


# ---------------------------------------------------------------------------------- identities


def silo_uid(silo) -> str:
    """A silo's identity on the fleet's topics, from what places it (``[silo]``): two tractors
    configured for the same silo meet on the same topics without a shared secret name."""
    keys = ("datum_lat_deg", "datum_lon_deg", "datum_h_m", "axis_azimuth_deg", "length_m", "width_m", "cell_m",
            "margin_m", "back_wall")
    text = "|".join(f"{k}={getattr(silo, k)!r}" for k in keys)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def grid_digest(grid) -> int:
    """CRC-32 of the grid's cells (a tile is merged only onto the grid it was cut from)."""
    return zlib.crc32(struct.pack("<iiddd", grid.nu, grid.nv, grid.cell_m, grid.u0_m, grid.v0_m))


# ---------------------------------------------------------------------------------- topics


def silo_topic(uid: str) -> str:
    return f"{ROOT}/silo/{uid}"


def tile_topic(uid: str, source: str, layer: str, tile: int) -> str:
    return f"{silo_topic(uid)}/tiles/{source}/{layer}/{tile}"


def pose_topic(uid: str, source: str) -> str:
    return f"{silo_topic(uid)}/pose/{source}"


def member_topic(uid: str, source: str) -> str:
    return f"{silo_topic(uid)}/members/{source}"


def status_topic(uid: str, source: str) -> str:
    return f"{silo_topic(uid)}/status/{source}"


def parse_topic(uid: str, topic: str) -> tuple[str, str, str | None, int | None] | None:
    """(kind, source, layer, tile) of one of this silo's topics; None for any other topic."""
    prefix = silo_topic(uid) + "/"
    if not topic.startswith(prefix):
        return None
    parts = topic[len(prefix):].split("/")
    if len(parts) == 4 and parts[0] == "tiles" and parts[2] in _LAYER_CODE and parts[3].isdigit():
        return "tiles", parts[1], parts[2], int(parts[3])
    if len(parts) == 2 and parts[0] in ("pose", "members", "status"):
        return parts[0], parts[1], None, None
    return None


# ---------------------------------------------------------------------------------- tiles


def quantise(d: TileDelta) -> TileDelta:
    """The delta as it reads after a trip over the wire."""
    return decode_tile(encode_tile(d, 0))


def encode_tile(d: TileDelta, grid: int) -> bytes:
    """One tile delta's payload; ``grid``: :func:`grid_digest` of the grid it was cut from."""
    name = d.source.encode()
    if not NAME_RE.match(d.source):
        raise WireError(f"source name {d.source!r} is not a topic-safe name (letters, digits, _ and -, 1 to 32)")
    if d.layer == SURFACE:
        T = d.height_m.shape[0]
        h = np.asarray(d.height_m, np.float64).reshape(-1)
        var = np.asarray(d.variance_m2, np.float64).reshape(-1)
        seen = np.asarray(d.seen_ms, np.int64).reshape(-1)
        known = np.isfinite(h) & np.isfinite(var) & (var > 0) & (seen != NEVER_MS)  # a cell is known whole
        mm = np.rint(h[known] * 1000.0).astype(np.int64)
        ref_mm = int(mm.min()) if mm.size else 0
        mm = np.clip(mm - ref_mm, 0, _H_SPAN_MM)
        steps = np.diff(mm, prepend=0).astype("<i2")  # each known cell from the one before it, row-major
        v_code = np.clip(np.rint(np.log2(var[known]) * _VAR_STEPS) + _VAR_ZERO, _VAR_LO, _VAR_HI).astype("<u2")
        t_ref = int(seen[known].min()) if mm.size else 0
        t_code = np.clip((seen[known] - t_ref) // TIME_UNIT_MS, 0, _U32_NEVER).astype("<u4")
        body = (struct.pack("<Hi", int(known.sum()), ref_mm) + np.packbits(known).tobytes()
                + _shuffle(steps) + _shuffle(v_code) + _shuffle(t_code))
    elif d.layer == PASSES:
        T = d.passes.shape[0]
        t_ref = 0
        body = _shuffle(np.clip(d.passes, 0, _U16_NAN).astype("<u2"))
    elif d.layer == COMPACTION:
        T = d.layer_passes.shape[0]
        t_ref = 0
        body = b"".join(_shuffle(a) for a in (np.clip(d.layer_passes, 0, _U16_NAN - 1).astype("<u2"),
                                               _mm_code(d.thickness_m), _mm_code(d.settlement_m)))
    else:
        raise WireError(f"layer {d.layer!r} is not one of {sorted(_LAYER_CODE)}")
    head = _HEAD.pack(MAGIC, VERSION, _LAYER_CODE[d.layer], T, d.tile, grid, d.epoch, d.seq, d.session, t_ref,
                      len(name))
    z = getattr(_ZSTD, "c", None)
    if z is None:
        z = _ZSTD.c = zstandard.ZstdCompressor(level=9)
    return head + name + z.compress(body)


def _mm_code(a: np.ndarray) -> np.ndarray:
    """Metres as u16 millimetres (0..65534), 65535 unknown (NaN)."""
    a = np.asarray(a, np.float64)
    with np.errstate(invalid="ignore"):
        mm = np.clip(np.rint(np.nan_to_num(a, nan=0.0) * 1000.0), 0, _U16_NAN - 1)
    return np.where(np.isfinite(a), mm, _U16_NAN).astype("<u2")


def _mm_of(code: np.ndarray, T: int) -> np.ndarray:
    return np.where(code == _U16_NAN, np.nan, code / 1000.0).astype(np.float32).reshape(T, T)


def _shuffle(a: np.ndarray) -> bytes:
    """The array's bytes grouped by significance (byte plane 0 of every value, then plane 1, ...)."""
    return np.ascontiguousarray(a).reshape(-1).view(np.uint8).reshape(-1, a.dtype.itemsize).T.tobytes()


def _unshuffle(body: bytes, dtype: str, n: int, offset: int) -> np.ndarray:
    size = np.dtype(dtype).itemsize
    planes = np.frombuffer(body, np.uint8, n * size, offset).reshape(size, n)
    return planes.T.copy().view(dtype).reshape(-1)


def peek_grid(buf: bytes) -> int:
    """The grid digest a tile payload was cut for (checked to be a payload of this version)."""
    _check_head(buf)
    return _HEAD.unpack_from(buf)[5]


def _check_head(buf: bytes) -> tuple:
    if len(buf) < _HEAD.size:
        raise WireError(f"a tile payload of {len(buf)} bytes is shorter than its header ({_HEAD.size})")
    if len(buf) > MAX_PAYLOAD:
        raise WireError(f"a tile payload of {len(buf)} bytes is larger than {MAX_PAYLOAD}")
    f = _HEAD.unpack_from(buf)
    if f[0] != MAGIC:
        raise WireError(f"not a tile payload (magic {f[0]!r})")
    if f[1] != VERSION:
        raise WireError(f"tile payload of version {f[1]}; this daemon reads version {VERSION}")
    if f[2] not in _LAYER_OF:
        raise WireError(f"tile payload of unknown layer code {f[2]}")
    if not 1 <= f[3] <= 256:
        raise WireError(f"tile side {f[3]} out of range 1..256")
    return f


def decode_tile(buf: bytes) -> TileDelta:
    """A tile payload back to a :class:`TileDelta`; :class:`WireError` for anything else."""
    _, _, code, T, tile, _grid, epoch, seq, session, t_ref, n = _check_head(buf)
    off = _HEAD.size
    try:
        source = bytes(buf[off:off + n]).decode()
    except UnicodeDecodeError:
        raise WireError("the source's name is not UTF-8") from None
    if not NAME_RE.match(source):
        raise WireError(f"source name {source!r} is not a topic-safe name")
    layer = _LAYER_OF[code]
    cells = T * T
    mask_b = -(-cells // 8)
    limit = {SURFACE: 6 + mask_b + 8 * cells, PASSES: 2 * cells, COMPACTION: 6 * cells}[layer]
    try:
        body = zstandard.ZstdDecompressor().decompress(bytes(buf[off + n:]), max_output_size=limit)
    except zstandard.ZstdError as exc:
        raise WireError(f"the tile's body does not decompress ({exc})") from None
    if layer == PASSES:
        if len(body) != 2 * cells:
            raise WireError(f"the tile's body holds {len(body)} bytes; a passes tile of side {T} holds {2 * cells}")
        passes = _unshuffle(body, "<u2", cells, 0).reshape(T, T).astype(np.int32)
        return TileDelta(source, layer, tile, epoch, seq, session, passes=passes)
    if layer == COMPACTION:
        if len(body) != 6 * cells:
            raise WireError(f"the tile's body holds {len(body)} bytes; a compaction tile of side {T} holds {6 * cells}")
        lp, thick, settle = (_unshuffle(body, "<u2", cells, i * 2 * cells) for i in range(3))
        if (lp == _U16_NAN).any():
            raise WireError("a layer pass count of 65535 (not a count)")
        return TileDelta(source, layer, tile, epoch, seq, session, layer_passes=lp.reshape(T, T).astype(np.int32),
                         thickness_m=_mm_of(thick, T), settlement_m=_mm_of(settle, T))
    if len(body) < 6 + mask_b:
        raise WireError(f"the tile's body of {len(body)} bytes is shorter than its count and mask")
    count, ref_mm = struct.unpack_from("<Hi", body)
    known = np.unpackbits(np.frombuffer(body, np.uint8, mask_b, 6), count=cells).astype(bool)
    if int(known.sum()) != count or len(body) != 6 + mask_b + 8 * count:
        raise WireError(f"the tile's body ({len(body)} bytes) does not hold the {count} known cells its mask says")
    o = 6 + mask_b
    steps = _unshuffle(body, "<i2", count, o)
    v_code = _unshuffle(body, "<u2", count, o + 2 * count)
    t_code = _unshuffle(body, "<u4", count, o + 4 * count)
    if ((v_code < _VAR_LO) | (v_code > _VAR_HI)).any():
        raise WireError(f"a variance code outside {_VAR_LO}..{_VAR_HI}")
    mm = np.cumsum(steps.astype(np.int64))
    if count and (mm.min() < 0 or mm.max() > _H_SPAN_MM):
        raise WireError("heights outside the tile's span")
    h = np.full(cells, np.nan, np.float32)
    var = np.full(cells, np.nan, np.float32)
    seen = np.full(cells, NEVER_MS, np.int64)
    h[known] = ((ref_mm + mm) / 1000.0).astype(np.float32)
    var[known] = np.exp2((v_code.astype(np.float64) - _VAR_ZERO) / _VAR_STEPS).astype(np.float32)
    seen[known] = t_ref + t_code.astype(np.int64) * TIME_UNIT_MS
    h, var, seen = h.reshape(T, T), var.reshape(T, T), seen.reshape(T, T)
    return TileDelta(source, layer, tile, epoch, seq, session, height_m=h, variance_m2=var, seen_ms=seen)


# ---------------------------------------------------------------------------------- poses and members

_POSE = struct.Struct("<4sBBqfffffB")  # magic, version, fix, utc_ms, e, n, u (site m), yaw_deg, std_h_m, name len


def encode_pose(source: str, utc_ms: int, enu_m, yaw_deg: float, std_h_m: float, fix: int) -> bytes:
    """Where a tractor is (site ENU, heading from east counter-clockwise, degrees)."""
    name = source.encode()
    e, n, u = (float(x) for x in enu_m)
    return _POSE.pack(POSE_MAGIC, VERSION, int(fix) & 0xFF, int(utc_ms), e, n, u, float(yaw_deg), float(std_h_m),
                      len(name)) + name


def decode_pose(buf: bytes) -> dict:
    if len(buf) < _POSE.size or len(buf) > _POSE.size + 32:
        raise WireError(f"a pose payload of {len(buf)} bytes is not {_POSE.size} plus a name")
    magic, version, fix, utc_ms, e, n, u, yaw, std_h, ln = _POSE.unpack_from(buf)
    if magic != POSE_MAGIC or version != VERSION:
        raise WireError(f"not a pose payload of version {VERSION} (magic {magic!r}, version {version})")
    source = bytes(buf[_POSE.size:_POSE.size + ln]).decode(errors="replace")
    if not NAME_RE.match(source) or not all(math.isfinite(x) for x in (e, n, u, yaw, std_h)):
        raise WireError("a pose payload with a bad name or a non-finite value")
    return {"source": source, "utc_ms": utc_ms, "enu_m": (e, n, u), "yaw_deg": yaw, "std_h_m": std_h, "fix": fix}


def encode_member(source: str, state: str, epoch: int, session: int, utc_ms: int) -> bytes:
    """Membership (rare, small): JSON, so that ``mosquitto_sub`` shows who is on the silo."""
    return json.dumps({"v": VERSION, "source": source, "state": state, "epoch": int(epoch), "session": int(session),
                       "utc_ms": int(utc_ms)}, separators=(",", ":")).encode()


def decode_member(buf: bytes) -> dict:
    try:
        m = json.loads(bytes(buf[:1024]).decode()) if len(buf) <= 1024 else None
    except (UnicodeDecodeError, ValueError):
        m = None
    if not isinstance(m, dict) or m.get("v") != VERSION or m.get("state") not in ("online", "offline") \
            or not NAME_RE.match(str(m.get("source", ""))):
        raise WireError("not a membership payload of version 1")
    return m


#: what a status payload may carry besides its identity (anything else is dropped on decoding)
_STATUS_KEYS = {"session": int, "driver": str, "lane_v_m": float, "lane_number": int, "passes": int,
                "mapping": bool, "epoch": int, "manifest": bytes}

#: a manifest's buckets: the tiles of the grid cut in this many runs of consecutive tile numbers
MANIFEST_BUCKETS = 32
_MAN_ITEM = struct.Struct("<BIQ")


def bucket_of(tile: int, n_tiles: int, buckets: int = MANIFEST_BUCKETS) -> int:
    return int(tile) * buckets // max(1, int(n_tiles))


def bucket_tiles(bucket: int, n_tiles: int, buckets: int = MANIFEST_BUCKETS) -> range:
    """The tile numbers of one bucket (``bucket_of`` inverted)."""
    lo = -(-int(bucket) * n_tiles // buckets)
    hi = -(-(int(bucket) + 1) * n_tiles // buckets)
    return range(lo, hi)


def manifest(seqs: dict[tuple[str, int], int], n_tiles: int, buckets: int = MANIFEST_BUCKETS) -> bytes:
    """Which version of each tile a source's run holds on the broker, in ``buckets`` CRC-32s
    (4 bytes each, little-endian): ``seqs`` maps (layer, tile) to the round (``seq``) of the
    tile's newest acknowledged payload. A receiver computes the same from the deltas of that
    run it holds; a bucket that differs names the tiles to take again (docs/fleet.md, "Repair")."""
    items: list[list[tuple[int, int, int]]] = [[] for _ in range(buckets)]
    for (layer, tile), seq in seqs.items():
        items[bucket_of(tile, n_tiles, buckets)].append((_LAYER_CODE[layer], int(tile), int(seq)))
    out = bytearray()
    for its in items:
        crc = 0
        for it in sorted(its):
            crc = zlib.crc32(_MAN_ITEM.pack(*it), crc)
        out += struct.pack("<I", crc)
    return bytes(out)


def peek_version(buf: bytes) -> tuple[int, int]:
    """(epoch, seq) of a tile payload (its header only; the payload was made by this tractor)."""
    epoch, seq = struct.unpack_from("<QQ", buf, 16)
    return epoch, seq


def encode_status(source: str, utc_ms: int, **fields) -> bytes:
    """A tractor's status, every publish round (its heartbeat: a member not heard from for
    ``member_expiry_s`` is stale): its session, driver, the lane it claims, its passes. JSON."""
    body = {"v": VERSION, "source": source, "utc_ms": int(utc_ms)}
    body.update({k: fields[k] for k in _STATUS_KEYS if fields.get(k) is not None})
    if "manifest" in body:  # its run's tiles on the broker (``manifest``), base64
        body["manifest"] = base64.b64encode(body["manifest"]).decode()
    return json.dumps(body, separators=(",", ":")).encode()


def decode_status(buf: bytes) -> dict:
    try:
        m = json.loads(bytes(buf).decode()) if len(buf) <= 1024 else None
    except (UnicodeDecodeError, ValueError):
        m = None
    if not isinstance(m, dict) or m.get("v") != VERSION or not NAME_RE.match(str(m.get("source", ""))) \
            or not isinstance(m.get("utc_ms"), int):
        raise WireError("not a status payload of version 1")
    out = {"source": m["source"], "utc_ms": m["utc_ms"]}
    for k, kind in _STATUS_KEYS.items():
        x = m.get(k)
        if x is None:
            continue
        if kind is bytes and isinstance(x, str):
            try:
                raw = base64.b64decode(x, validate=True)
            except ValueError:
                raw = b""
            if len(raw) != 4 * MANIFEST_BUCKETS:
                raise WireError("a status payload's manifest is not one of this version")
            out[k] = raw
        elif kind is float and isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x):
            out[k] = float(x)
        elif kind is int and isinstance(x, int) and not isinstance(x, bool):
            out[k] = x
        elif kind in (str, bool) and isinstance(x, kind):
            out[k] = x[:64] if kind is str else x
        else:
            raise WireError(f"a status payload's {k} is not a {kind.__name__}")
    return out


__all__ = ["MANIFEST_BUCKETS", "bucket_of", "bucket_tiles", "manifest", "peek_version", "decode_status", "encode_status", "status_topic", "NAME_RE", "TIME_UNIT_MS", "VERSION", "WireError", "decode_member", "decode_pose", "decode_tile", "encode_member",
           "encode_pose", "encode_tile", "grid_digest", "member_topic", "parse_topic", "peek_grid", "pose_topic",
           "quantise", "silo_topic", "silo_uid", "tile_topic"]
