"""NMEA 0183 codec and epoch assembly of the RTK GNSS receiver (PROTOCOLS.md §3): pure, no I/O.

Bytes in, sentences and :class:`~symeterd.messages.GnssFix` out, like :mod:`scip` for the
lidar and :mod:`mt` for the IMU; the transport is :mod:`symeterd.drivers.gnss`.

* **Sentences.** :class:`NmeaStreamDecoder` frames ``$...*hh`` sentences out of any byte
  stream (NMEA mixed with UBX, RTCM or noise, PROTOCOLS §3.1) and decodes them with
  pynmeagps; bad checksums, malformed lines and foreign bytes are counted and skipped, never
  raised. Whole UBX and RTCM 3 frames are recognised and skipped as foreign, so a "$" in
  their binary payload is not a malformed sentence (docs/drivers.md, "Foreign frames").
  ``encode_gga`` / ``encode_rmc`` / ``encode_vtg`` / ``encode_gst`` / ``encode_zda`` /
  ``encode_hdt`` write sentences with correct checksums and high-precision fields (8 decimal
  minutes by default, like Trimble/u-blox HP NMEA) for the fake receiver.
* **Epoch assembly.** :class:`EpochAssembler` turns sentences into one
  :class:`~symeterd.messages.GnssFix` per GGA (§3.2). Receivers send the other sentences of an
  epoch before *or* after the GGA (u-blox: RMC, VTG, GGA, GSA, GSV, GLL, GST; Trimble: GGA,
  RMC), so sentences are grouped by their UTC time field: an epoch is **closed when a timed
  sentence with a different UTC time arrives** (the next epoch started), or by
  :meth:`EpochAssembler.flush` — the driver calls it once the line has been quiet for a
  short hold (half an epoch period, at most 0.1 s: ``drivers/gnss.py`` HOLD_MAX_S). Untimed sentences (VTG, HDT, THS, GSA) join the epoch
  that is open when they arrive (VTG only right after the sentence it always follows). Fix
  type comes from GGA quality only (never from RMC's mode letter: the Trimble capture keeps
  ``D`` while GGA says RTK fixed); a fix from fewer than ``min_sats_used`` satellites is no
  fix. Checksum-valid sentences with implausible fields (time, date, status, position; a
  VTG out of its place) are rejected and counted per reason (:data:`REJECT_REASONS`;
  docs/drivers.md, "Plausibility behind the checksum").
  :class:`GnssStreamDecoder` chains the two (bytes -> fixes).

Time (DESIGN §4): the UTC time of fix is mapped onto the host timeline by an
:class:`~symeterd.timebase.OffsetEstimator` fed with (UTC time of day, unwrapped over
midnight; arrival time of the GGA bytes), then ``latency_ms`` is subtracted.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from dataclasses import dataclass
from typing import Iterable

from pynmeagps import NMEAMessage
from pynmeagps.nmeatypes_core import GET, VALNONE

from symeterd.config import GnssConfig
from symeterd.drivers import rtcm, ubx
from symeterd.drivers._foreign import ForeignFrames
from symeterd.messages import FixType, GnssFix
from symeterd.timebase import OffsetEstimator

KNOT_MPS = 1852.0 / 3600.0
DAY_NS = 86_400_000_000_000
MAX_SENTENCE = 1024  # longer than NMEA's 82 because vendors print more decimals/fields
MAX_IDENTITIES = 32  # sentence identities counted (talker + id): a receiver sends a handful

# "$" + address + fields + "*" + 2 hex + line end; no "$" or "*" inside (a second "$" means the
# first sentence was truncated). Printable ASCII only: a bit flip into binary is malformed.
_CANDIDATE = re.compile(rb"[$\xb5\xd3]")  # a sentence, a UBX frame, an RTCM 3 frame
_SENTENCE = re.compile(rb"\$([\x20-\x23\x25-\x29\x2b-\x7e]{3,%d})\*([0-9A-Fa-f]{2})\r?\n" % MAX_SENTENCE)


# ================================================================================== sentences


@dataclass(frozen=True, eq=False)
class NmeaSentence:
    """One checksum-valid sentence. ``msg`` is pynmeagps' decode (None if it could not)."""

    raw: bytes  # the exact bytes from "$" to LF
    talker: str  # "GN", "GP", ... ("P" for proprietary)
    msg_id: str  # "GGA", "RMC", "GGAH", ...
    fields: tuple[str, ...]
    msg: NMEAMessage | None

    @property
    def identity(self) -> str:
        return self.talker + self.msg_id


def nmea_checksum(body: str | bytes) -> int:
    """XOR of all characters between "$" and "*" (PROTOCOLS §3.1)."""
    if isinstance(body, str):
        body = body.encode("ascii")
    c = 0
    for b in body:
        c ^= b
    return c


class NmeaStreamDecoder:
    """Incremental NMEA framer + pynmeagps decoder; like ``NMEAReader`` but never raises.

    ``feed(data)`` returns the sentences completed by ``data``. Damage counters:
    ``bad_checksum``, ``malformed`` (a "$" that did not start a valid sentence), ``undecoded``
    (valid checksum but pynmeagps could not decode the fields). Foreign input, normal on a
    u-blox port: ``ubx_frames`` and ``rtcm_frames`` (whole checksum-valid frames, skipped so
    that a "$" in their binary payload is never counted as malformed, :mod:`._foreign`) and
    ``other_bytes`` (every byte outside sentences: those frames, noise). ``sentences`` counts
    the checksum-valid sentences.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._pos = 0  # scan position in _buf (> 0 only while a binary frame is pending)
        self._foreign = ForeignFrames(ubx.KIND, rtcm.KIND)
        self.sentences = 0
        self.bad_checksum = 0
        self.malformed = 0
        self.undecoded = 0
        self.other_bytes = 0
        self.seen: dict[str, int] = {}  # sentences per identity ("GNGGA": 120), at most MAX_IDENTITIES

    def reset(self) -> None:
        self._buf.clear()
        self._pos = 0
        self._foreign.reset()

    def counters(self) -> dict:
        return {"sentences": self.sentences, "bad_checksum": self.bad_checksum, "malformed": self.malformed,
                "undecoded": self.undecoded, "other_bytes": self.other_bytes, **self._foreign.frames}

    @property
    def ubx_frames(self) -> int:
        return self._foreign.frames["ubx_frames"]

    @property
    def rtcm_frames(self) -> int:
        return self._foreign.frames["rtcm_frames"]

    def _damage(self, i: int, counter: str) -> None:
        if self._foreign.damage(i, counter):
            setattr(self, counter, getattr(self, counter) + 1)

    def feed(self, data: bytes) -> list[NmeaSentence]:
        buf = self._buf
        buf += data
        out: list[NmeaSentence] = []
        pos, late = self._foreign.resolve(buf, self._pos)
        self.other_bytes += pos - self._pos
        for counter, count in late.items():
            setattr(self, counter, getattr(self, counter) + count)
        n = len(buf)
        while pos < n:
            m = _CANDIDATE.search(buf, pos)
            if m is None:
                self.other_bytes += n - pos
                pos = n
                break
            i = m.start()
            self.other_bytes += i - pos
            pos = i
            if buf[i] != 0x24:  # "$" or else the first byte of a UBX / RTCM frame
                end = self._foreign.at(buf, i)
                if end < 0:
                    break  # binary header incomplete
                pos = end if end else i + 1
                self.other_bytes += pos - i
                continue
            m = _SENTENCE.match(buf, i)
            if m is not None:
                body, ck = m.group(1), m.group(2)
                pos = m.end()
                if nmea_checksum(body) != int(ck, 16):
                    self._damage(i, "bad_checksum")
                    continue
                self.sentences += 1
                sentence = self._decode(bytes(buf[i:pos]), body, ck)
                if sentence.identity in self.seen or len(self.seen) < MAX_IDENTITIES:
                    self.seen[sentence.identity] = self.seen.get(sentence.identity, 0) + 1
                out.append(sentence)
                continue
            # No match here: decide whether more bytes could still complete it.
            end = i + 1 + MAX_SENTENCE + 6
            window = buf[i + 1 : min(n, end)]
            if b"\n" not in window and b"$" not in window and n < end:
                break  # incomplete: wait for more bytes
            self._damage(i, "malformed")
            self.other_bytes += 1
            pos = i + 1
        self._pos = self._foreign.trim(buf, pos)
        return out

    def _decode(self, raw: bytes, body: bytes, ck: bytes) -> NmeaSentence:
        text = body.decode("ascii")
        head, *fields = text.split(",")
        s = 1 if head[:1] == "P" else 2
        talker, msg_id = head[:s], head[s:]
        msg = None
        try:
            # checksum already verified above; VALNONE so unknown talkers/IDs do not raise
            msg = NMEAMessage(talker, msg_id, GET, payload=list(fields), checksum=ck.decode(), validate=VALNONE)
        except Exception:  # pynmeagps raises assorted errors on odd field contents; counted, not fatal
            self.undecoded += 1
        return NmeaSentence(raw, talker, msg_id, tuple(fields), msg)


# ---------------------------------------------------------------------------- encoders


def encode_sentence(talker: str, msg_id: str, fields: Iterable[str]) -> bytes:
    """``$<talker><msg_id>,<fields>*hh\\r\\n`` with the checksum of PROTOCOLS §3.1."""
    body = ",".join([talker + msg_id, *fields])
    return f"${body}*{nmea_checksum(body):02X}\r\n".encode("ascii")


def _cs_of_day(utc_ns: int) -> tuple[int, dt.date]:
    """UTC rounded to 10 ms (NMEA's hhmmss.ss): centiseconds of the day and the date."""
    cs = (int(utc_ns) + 5_000_000) // 10_000_000
    day, cs_day = divmod(cs, 8_640_000)
    return cs_day, dt.date(1970, 1, 1) + dt.timedelta(days=day)


def format_time(utc_ns: int) -> str:
    cs, _ = _cs_of_day(utc_ns)
    s, c = divmod(cs, 100)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h:02d}{m:02d}{s:02d}.{c:02d}"


def format_date(utc_ns: int) -> str:
    _, d = _cs_of_day(utc_ns)
    return f"{d.day:02d}{d.month:02d}{d.year % 100:02d}"


def format_latlon(value_deg: float, is_lat: bool, decimals: int = 8) -> tuple[str, str]:
    """(d)ddmm.mmmmmmmm and hemisphere letter; empty strings for NaN."""
    if value_deg is None or not math.isfinite(value_deg):
        return "", ""
    total_min = round(abs(value_deg) * 60.0, decimals)
    deg = int(total_min // 60)
    minutes = total_min - deg * 60
    width = 3 + decimals  # "mm." + decimals
    text = f"{deg:0{2 if is_lat else 3}d}{minutes:0{width}.{decimals}f}"
    hemi = ("N" if value_deg >= 0 else "S") if is_lat else ("E" if value_deg >= 0 else "W")
    return text, hemi


def _f(value: float, fmt: str) -> str:
    return "" if value is None or not math.isfinite(value) else format(value, fmt)


MODE_LETTER = {0: "N", 1: "A", 2: "D", 3: "P", 4: "R", 5: "F", 6: "E", 7: "M", 8: "S"}  # PROTOCOLS §3.2


def encode_gga(utc_ns: int, lat_deg: float, lon_deg: float, quality: int, num_sats: int, hdop: float,
               alt_msl_m: float, geoid_sep_m: float, age_s: float = math.nan, station_id: int = -1,
               talker: str = "GN", decimals: int = 8) -> bytes:
    lat, ns = format_latlon(lat_deg, True, decimals)
    lon, ew = format_latlon(lon_deg, False, decimals)
    fields = [format_time(utc_ns), lat, ns, lon, ew, str(int(quality)), f"{int(num_sats):02d}", _f(hdop, ".2f"),
              _f(alt_msl_m, ".4f"), "M", _f(geoid_sep_m, ".4f"), "M", _f(age_s, ".1f"),
              f"{station_id:04d}" if station_id is not None and station_id >= 0 else ""]
    return encode_sentence(talker, "GGA", fields)


def encode_rmc(utc_ns: int, lat_deg: float, lon_deg: float, speed_mps: float, course_deg: float,
               quality: int = 1, talker: str = "GN", decimals: int = 8) -> bytes:
    lat, ns = format_latlon(lat_deg, True, decimals)
    lon, ew = format_latlon(lon_deg, False, decimals)
    status = "A" if quality > 0 else "V"
    fields = [format_time(utc_ns), status, lat, ns, lon, ew, _f(speed_mps / KNOT_MPS, ".3f"), _f(course_deg, ".2f"),
              format_date(utc_ns), "", "", MODE_LETTER.get(int(quality), "N"), "V"]
    return encode_sentence(talker, "RMC", fields)


def encode_vtg(course_deg: float, speed_mps: float, quality: int = 1, talker: str = "GN") -> bytes:
    fields = [_f(course_deg, ".2f"), "T", "", "M", _f(speed_mps / KNOT_MPS, ".3f"), "N",
              _f(speed_mps * 3.6, ".3f"), "K", MODE_LETTER.get(int(quality), "N")]
    return encode_sentence(talker, "VTG", fields)


def encode_gst(utc_ns: int, std_lat_m: float, std_lon_m: float, std_alt_m: float, rms_m: float = math.nan,
               std_major_m: float | None = None, std_minor_m: float | None = None, orient_deg: float = 0.0,
               talker: str = "GN") -> bytes:
    major = max(std_lat_m, std_lon_m) if std_major_m is None else std_major_m
    minor = min(std_lat_m, std_lon_m) if std_minor_m is None else std_minor_m
    fields = [format_time(utc_ns), _f(rms_m, ".3f"), _f(major, ".4f"), _f(minor, ".4f"), _f(orient_deg, ".1f"),
              _f(std_lat_m, ".4f"), _f(std_lon_m, ".4f"), _f(std_alt_m, ".4f")]
    return encode_sentence(talker, "GST", fields)


def encode_zda(utc_ns: int, talker: str = "GN") -> bytes:
    _, d = _cs_of_day(utc_ns)
    return encode_sentence(talker, "ZDA", [format_time(utc_ns), f"{d.day:02d}", f"{d.month:02d}", f"{d.year:04d}",
                                           "00", "00"])


def encode_hdt(heading_deg: float, talker: str = "GN") -> bytes:
    return encode_sentence(talker, "HDT", [_f(heading_deg, ".3f"), "T"])


# ===================================================================================== epochs


def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def _tod_ns(t) -> int | None:
    if not isinstance(t, dt.time):
        return None
    return ((t.hour * 60 + t.minute) * 60 + t.second) * 1_000_000_000 + t.microsecond * 1000


# Field formats (NMEA 0183: hhmmss.ss, ddmmyy, ddmm.mm / dddmm.mm). An 8-bit XOR misses two
# flips in the same bit position and a spliced sentence can carry a valid checksum, so the
# fields an epoch is built from are checked before they are trusted (docs/drivers.md).
_TIME = re.compile(r"([01]\d|2[0-3])[0-5]\d([0-5]\d|60)(\.\d+)?")
_DATE6 = re.compile(r"\d{6}")
_LAT = re.compile(r"(\d{2})([0-5]\d(\.\d+)?)")
_LON = re.compile(r"(\d{3})([0-5]\d(\.\d+)?)")
_MAX_DATE_STEP = dt.timedelta(days=1)  # consecutive epochs' dates differ by midnight at most
#: why a checksum-valid sentence was not trusted (driver status, data_errors)
REJECT_REASONS = ("bad_time", "bad_date", "bad_status", "bad_position", "unplaced_vtg")


def _calendar(day: str, month: str, year: str) -> dt.date | None:
    try:
        return dt.date(int(year), int(month), int(day))
    except ValueError:
        return None


def _latlon_ok(value: str, hemi: str, pattern: re.Pattern, hemis: str, max_deg: int) -> bool:
    if not value:
        return True  # no position (no fix; some receivers still print the hemisphere letter)
    m = pattern.fullmatch(value)
    return m is not None and int(m.group(1)) <= max_deg and len(hemi) == 1 and hemi in hemis


# msg IDs handled -> role. Unicore "H" variants (GGAH, RMCH, GSTH ...) describe the *secondary*
# antenna of a dual-antenna receiver (pynmeagps NMEA_MSGIDS): decoded but not used for the fix.
_ROLE = {"GGA": "GGA", "RMC": "RMC", "VTG": "VTG", "GST": "GST", "HDT": "HDG", "THS": "HDG", "ZDA": "ZDA",
         "GSA": "GSA"}
_TIMED = {"GGA", "RMC", "GST", "ZDA"}


class _Epoch:
    __slots__ = ("tod_ns", "gga", "gga_raw", "arrival_ns", "rmc", "vtg", "gst", "heading", "date")

    def __init__(self) -> None:
        self.tod_ns: int | None = None
        self.gga = None
        self.gga_raw: bytes = b""
        self.arrival_ns = 0
        self.rmc = self.vtg = self.gst = None
        self.heading = math.nan
        self.date: dt.date | None = None


class EpochAssembler:
    """Groups sentences by UTC time and emits one :class:`GnssFix` per GGA (module docstring).

    ``add(sentence, arrival_ns)`` returns the fixes of epochs the sentence closed;
    ``flush()`` closes the open epoch. ``arrival_ns`` is the host time the bytes arrived.
    """

    #: a jump of the (arrival - UTC) difference by more than this resets the time mapping
    RESYNC_NS = 2_000_000_000

    def __init__(self, cfg: GnssConfig | None = None, estimator: OffsetEstimator | None = None):
        self.cfg = cfg or GnssConfig()
        self.latency_ns = int(self.cfg.latency_ms * 1e6)
        self.estimator = estimator or OffsetEstimator(window=100)
        self._cur = _Epoch()
        self._date: dt.date | None = None
        self._date_tod: int = 0
        self._day = 0  # midnight crossings of the sensor timeline
        self._last_tod: int | None = None
        self.last_gga_raw: bytes | None = None  # latest GGA with a position (for NTRIP upload)
        self.pdop = math.nan  # from the latest GSA (in the driver's status)
        self.ggas = 0
        self.fixes = 0
        self.duplicates = 0
        self.orphans = 0  # epochs with extras but no GGA
        self.resyncs = 0
        self.min_sats = self.cfg.min_sats_used
        self.too_few_satellites = 0  # GGAs with a fix from fewer than min_sats: taken as no fix
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)  # implausible sentences, by reason
        self._ref_date: dt.date | None = None  # the latest trusted date
        self._date_candidate: dt.date | None = None  # a date that disagreed with it (once)
        self._prev_id: str | None = None  # msg ID of the sentence before the current one
        self._vtg_after: str | None = None  # the sentence a VTG follows in this receiver's order
        self._vtg_candidate: str | None = None

    @property
    def pending(self) -> bool:
        """An epoch with a GGA is waiting for its closing condition."""
        return self._cur.gga is not None

    def reset(self) -> None:
        """Forget the open epoch and the time mapping (after a reconnect)."""
        self._cur = _Epoch()
        self.estimator.reset()
        self._last_tod = None
        self._prev_id = None

    def add(self, s: NmeaSentence, arrival_ns: int) -> list[GnssFix]:
        role = _ROLE.get(s.msg_id)
        msg = s.msg
        prev, self._prev_id = self._prev_id, s.msg_id
        if role is None or msg is None:
            return []
        if role == "VTG" and prev is None:
            return []  # first sentence after a (re)connect: nothing to place it after
        reason = self._implausible(role, s.fields)
        if reason is None and role == "VTG" and not self._vtg_in_place(prev):
            reason = "unplaced_vtg"
        if reason is not None:
            self.rejected[reason] += 1
            return []
        if role in ("RMC", "ZDA") and not self._date_consistent(s.fields, role):
            self.rejected["bad_date"] += 1
            return []
        out: list[GnssFix] = []
        tod = _tod_ns(getattr(msg, "time", None)) if role in _TIMED else None
        cur = self._cur
        if tod is not None and cur.tod_ns is not None and tod != cur.tod_ns:
            out += self.flush()
            cur = self._cur
        if tod is not None and cur.tod_ns is None:
            cur.tod_ns = tod
        if role == "GGA":
            self.ggas += 1
            if cur.gga is not None:
                self.duplicates += 1  # e.g. GPGGA + GNGGA of the same epoch: keep the first
                return out
            cur.gga, cur.gga_raw, cur.arrival_ns = msg, s.raw, arrival_ns
            if tod is None:  # no time in the GGA (no fix yet): nothing to group by
                out += self.flush()
        elif role == "RMC":
            cur.rmc = msg
            d = getattr(msg, "date", None)
            if isinstance(d, dt.date):
                cur.date = d
        elif role == "ZDA":
            try:
                cur.date = dt.date(int(msg.year), int(msg.month), int(msg.day))
            except (AttributeError, TypeError, ValueError):
                pass
        elif role == "VTG":
            cur.vtg = msg
        elif role == "GST":
            cur.gst = msg
        elif role == "HDG":
            h = _num(getattr(msg, "headingT", getattr(msg, "headt", None)))
            if getattr(msg, "mi", "A") != "V" and math.isfinite(h):  # THS mode V = invalid
                cur.heading = h
        elif role == "GSA":
            self.pdop = _num(getattr(msg, "PDOP", None))
        return out

    # ------------------------------------------------------------------ plausibility
    @staticmethod
    def _implausible(role: str, f: tuple[str, ...]) -> str | None:
        """The reason a sentence's fields are not well-formed (None: they are)."""
        def field(k: int) -> str:
            return f[k] if k < len(f) else ""

        if role in _TIMED and field(0) and not _TIME.fullmatch(field(0)):
            return "bad_time"
        if role == "GGA":
            if field(5) and not (len(field(5)) == 1 and field(5) in "012345678"):  # PROTOCOLS §3.2
                return "bad_status"
            if not (_latlon_ok(field(1), field(2), _LAT, "NS", 90) and _latlon_ok(field(3), field(4), _LON, "EW", 180)):
                return "bad_position"
        elif role == "RMC":
            if field(1) not in ("A", "V"):
                return "bad_status"
            if not (_latlon_ok(field(2), field(3), _LAT, "NS", 90) and _latlon_ok(field(4), field(5), _LON, "EW", 180)):
                return "bad_position"
            d = field(8)
            if d and not (_DATE6.fullmatch(d) and _calendar(d[:2], d[2:4], "20" + d[4:])):
                return "bad_date"
        elif role == "ZDA" and (field(1) or field(2) or field(3)):
            if not (field(3).isdigit() and _calendar(field(1), field(2), field(3))):
                return "bad_date"
        return None

    def _date_consistent(self, f: tuple[str, ...], role: str) -> bool:
        """A well-formed date within a day of the latest trusted one (the first date is trusted;
        a different date seen twice in a row is a real change and becomes the reference)."""
        k = 8 if role == "RMC" else 1
        if len(f) <= k or not f[k]:
            return True
        d = f[k]
        date = _calendar(d[:2], d[2:4], "20" + d[4:]) if role == "RMC" else _calendar(f[1], f[2], f[3])
        ref = self._ref_date
        if ref is None or abs(date - ref) <= _MAX_DATE_STEP or (
                self._date_candidate is not None and abs(date - self._date_candidate) <= _MAX_DATE_STEP):
            self._ref_date, self._date_candidate = date, None
            return True
        self._date_candidate = date
        return False

    def _vtg_in_place(self, prev: str) -> bool:
        """VTG has no time: it belongs to the open epoch only where this receiver puts it, after
        the sentence it always follows (u-blox: RMC). After any other sentence the
        one before it was lost (it may be the next epoch's RMC), so it is not attached; a new
        predecessor seen twice in a row is a change of the receiver's output and learnt."""
        if self._vtg_after is None or prev == self._vtg_after:
            self._vtg_after, self._vtg_candidate = prev, None
            return True
        if prev == self._vtg_candidate:
            self._vtg_after, self._vtg_candidate = prev, None
            return True
        self._vtg_candidate = prev
        return False

    def flush(self) -> list[GnssFix]:
        cur, self._cur = self._cur, _Epoch()
        if cur.gga is None:
            if cur.tod_ns is not None:
                self.orphans += 1
            return []
        return [self._build(cur)]

    # ------------------------------------------------------------------ internals
    def _host_time(self, tod: int | None, arrival_ns: int) -> int:
        if tod is None:
            return arrival_ns - self.latency_ns
        if self._last_tod is not None and tod < self._last_tod - DAY_NS // 2:
            self._day += 1  # crossed UTC midnight
        elif self._last_tod is not None and tod > self._last_tod + DAY_NS // 2:
            self._day -= 1  # a late sentence from before midnight
        self._last_tod = tod
        sensor = self._day * DAY_NS + tod
        est = self.estimator
        if est.offset_ns is not None and abs((arrival_ns - sensor) - est.offset_ns) > self.RESYNC_NS:
            est.reset()  # receiver time jumped (or a log splice): start the mapping again
            self.resyncs += 1
        return est.update(sensor, arrival_ns) - self.latency_ns

    def _utc_ns(self, cur: _Epoch) -> int:
        tod = cur.tod_ns
        if tod is None:
            return 0
        date = cur.date
        if date is not None:
            self._date, self._date_tod = date, tod
        elif self._date is not None:
            date = self._date
            if tod < self._date_tod - DAY_NS // 2:
                date = date + dt.timedelta(days=1)
        if date is None:
            return 0
        return (date - dt.date(1970, 1, 1)).days * DAY_NS + tod

    def _build(self, cur: _Epoch) -> GnssFix:
        g = cur.gga
        q = getattr(g, "quality", 0)
        quality = q if isinstance(q, int) else 0
        fix = FixType.from_gga_quality(quality)
        lat, lon = _num(getattr(g, "lat", None)), _num(getattr(g, "lon", None))
        if not (math.isfinite(lat) and math.isfinite(lon)):
            fix = FixType.NONE
        num_sats = getattr(g, "numSV", 0)
        num_sats = num_sats if isinstance(num_sats, int) else 0  # empty = none used (as gpsd)
        if fix != FixType.NONE and num_sats < self.min_sats:
            fix = FixType.NONE  # no solution from so few satellites, whatever the quality says
            self.too_few_satellites += 1
        std_n = std_e = std_u = math.nan
        if cur.gst is not None:
            std_n, std_e, std_u = (_num(getattr(cur.gst, k, None)) for k in ("stdLat", "stdLong", "stdAlt"))
        if not (math.isfinite(std_n) and math.isfinite(std_e)):
            std_n = std_e = self.cfg.default_std_m(fix)
        if not math.isfinite(std_u):
            std_u = max(std_n, std_e) * self.cfg.vertical_factor
        speed = course = math.nan
        if cur.vtg is not None:
            kmh, kn = _num(getattr(cur.vtg, "sogk", None)), _num(getattr(cur.vtg, "sogn", None))
            speed = kmh / 3.6 if math.isfinite(kmh) else kn * KNOT_MPS
            course = _num(getattr(cur.vtg, "cogt", None))
        if cur.rmc is not None:
            if not math.isfinite(speed):
                speed = _num(getattr(cur.rmc, "spd", None)) * KNOT_MPS
            if not math.isfinite(course):
                course = _num(getattr(cur.rmc, "cog", None))
        station = getattr(g, "diffStation", "")
        t_ns = self._host_time(cur.tod_ns, cur.arrival_ns)
        self.fixes += 1
        if fix != FixType.NONE:
            self.last_gga_raw = cur.gga_raw
        return GnssFix(
            t_ns=t_ns,
            utc_ns=self._utc_ns(cur),
            fix=fix,
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=_num(getattr(g, "alt", None)),
            geoid_sep_m=_num(getattr(g, "sep", None)) if math.isfinite(_num(getattr(g, "sep", None))) else 0.0,
            num_sats=num_sats,
            hdop=_num(getattr(g, "HDOP", None)),
            age_s=_num(getattr(g, "diffAge", None)),
            station_id=station if isinstance(station, int) else -1,
            std_east_m=std_e,
            std_north_m=std_n,
            std_up_m=std_u,
            speed_mps=speed,
            course_deg=course,
            heading_deg=cur.heading,
            gga_quality=quality,
        )


class GnssStreamDecoder:
    """Bytes -> GnssFix: :class:`NmeaStreamDecoder` + :class:`EpochAssembler` (the driver's
    decoder; captures and benches feed it whole files)."""

    def __init__(self, cfg: GnssConfig | None = None):
        self.nmea = NmeaStreamDecoder()
        self.assembler = EpochAssembler(cfg)

    def feed(self, data: bytes, arrival_ns: int) -> list[GnssFix]:
        out: list[GnssFix] = []
        for s in self.nmea.feed(data):
            out += self.assembler.add(s, arrival_ns)
        return out

    def flush(self) -> list[GnssFix]:
        return self.assembler.flush()
