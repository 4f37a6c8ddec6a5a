"""NTRIP client (v1 and v2) for RTCM corrections (PROTOCOLS.md §3.5).

Request: ``GET /MOUNT HTTP/1.0`` (v1) or ``HTTP/1.1`` + ``Ntrip-Version: Ntrip/2.0`` (v2),
Basic auth. Answers recognised: ``ICY 200 OK`` (v1, also sent by RTKLIB str2str to v2
requests), ``HTTP/1.x 200 OK`` with ``gnss/data`` (v2, often ``Transfer-Encoding: chunked``),
a source table (``SOURCETABLE 200 OK`` or ``Content-Type: gnss/sourcetable``: the mount point
does not exist), ``401`` (bad credentials). The rover's GGA is sent every
``gga_interval_s`` (v1 in the stream after the header, v2 also as ``Ntrip-GGA`` at connect)
so VRS / nearest-base casters can serve it.

The pure parts (:func:`build_request`, :func:`parse_response_head`, :class:`ChunkedDecoder`,
:func:`parse_sourcetable`) do no I/O; :class:`NtripClient` is an :class:`RtcmSource` for
:class:`symeterd.drivers.rtcm.RtcmRelay`.
"""

from __future__ import annotations

import asyncio
import base64
import logging
from dataclasses import dataclass, field
from typing import Awaitable, Callable, TypeVar

from symeterd.config import NtripConfig
from symeterd.drivers import memlink  # (a replay's in-process peer; asyncio's otherwise)
from symeterd.drivers._policy import START_S, Backoff, DriverEvents, DriverStatus, Outages, tap
from symeterd.messages import Message, Severity
from symeterd.timebase import Clock

USER_AGENT = "NTRIP symeterd/0.1"
MAX_HEAD_BYTES = 16384
CONNECT_TIMEOUT_S = 10.0
DATA_TIMEOUT_S = 15.0  # no byte from the caster for this long = dead connection
STEADY_SESSION_S = 30.0  # a stream that ran this long starts the back-off schedule again

T = TypeVar("T")

log = logging.getLogger(__name__)


class NtripError(Exception):
    """A protocol-level failure; ``kind`` is the event kind, ``str()`` a sentence for the operator."""

    def __init__(self, kind: str, message: str, severity: Severity = Severity.WARNING, **data):
        super().__init__(message)
        self.kind = kind
        self.severity = severity
        self.data = data


def build_request(cfg: NtripConfig, mountpoint: str | None = None, gga: bytes | None = None) -> bytes:
    """The HTTP request for ``mountpoint`` (default ``cfg.mountpoint``; "" = source table)."""
    mount = cfg.mountpoint if mountpoint is None else mountpoint
    proto = "HTTP/1.1" if cfg.version == 2 else "HTTP/1.0"
    lines = [f"GET /{mount} {proto}", f"User-Agent: {USER_AGENT}", "Accept: */*"]
    if cfg.version == 2:
        lines += [f"Host: {cfg.host}:{cfg.port}", "Ntrip-Version: Ntrip/2.0", "Connection: close"]
        if gga:
            lines.append("Ntrip-GGA: " + gga.decode("ascii", "replace").strip())
    if cfg.user or cfg.password:
        token = base64.b64encode(f"{cfg.user}:{cfg.password}".encode()).decode("ascii")
        lines.append(f"Authorization: Basic {token}")
    return ("\r\n".join(lines) + "\r\n\r\n").encode("ascii", "replace")


@dataclass
class ResponseHead:
    """Status line and headers of a caster's answer."""

    status_line: str
    code: int
    kind: str  # "data", "sourcetable", "unauthorized", "not_found", "error"
    headers: dict[str, str] = field(default_factory=dict)

    @property
    def chunked(self) -> bool:
        return "chunked" in self.headers.get("transfer-encoding", "").lower()


def parse_response_head(head: bytes) -> ResponseHead:
    """Classify the response header block (everything before the blank line)."""
    text = head.decode("latin-1")
    lines = text.replace("\r\n", "\n").split("\n")
    status = lines[0].strip()
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if ":" in line:
            k, v = line.split(":", 1)
            headers[k.strip().lower()] = v.strip()
    parts = status.split()
    code = 0
    if len(parts) >= 2 and parts[1].isdigit():
        code = int(parts[1])
    ctype = headers.get("content-type", "").lower()
    if status.startswith("SOURCETABLE") or "gnss/sourcetable" in ctype:
        kind = "sourcetable"
    elif status.startswith("ICY 200"):
        kind = "data"
    elif code == 200:
        # a v2 caster answering 200 with text/plain is a source table (sapos capture)
        kind = "sourcetable" if ctype.startswith("text/plain") else "data"
    elif code == 401:
        kind = "unauthorized"
    elif code == 404:
        kind = "not_found"
    else:
        kind = "error"
    return ResponseHead(status, code, kind, headers)


def parse_sourcetable(body: bytes) -> list[dict]:
    """The ``STR;`` records of a source table: mountpoint, identifier, format, nav system, lat, lon."""
    out = []
    for line in body.decode("latin-1").splitlines():
        if not line.startswith("STR;"):
            continue
        f = line.split(";")
        rec = {"mountpoint": f[1] if len(f) > 1 else "", "identifier": f[2] if len(f) > 2 else "",
               "format": f[3] if len(f) > 3 else "", "nav_system": f[6] if len(f) > 6 else ""}
        try:
            rec["lat_deg"], rec["lon_deg"] = float(f[9]), float(f[10])
        except (IndexError, ValueError):
            pass
        out.append(rec)
    return out


class ChunkedDecoder:
    """Incremental HTTP/1.1 chunked transfer decoding (RFC 9112 §7.1).

    ``feed(data)`` returns the body bytes completed so far; ``done`` after the last chunk.
    Raises :class:`NtripError` on a malformed size line (the connection is then unusable).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._remaining = 0  # body bytes left in the current chunk
        self._state = "size"  # size | data | crlf | trailer | done
        self.done = False

    def feed(self, data: bytes) -> bytes:
        self._buf += data
        out = bytearray()
        buf = self._buf
        while buf:
            if self._state == "size":
                nl = buf.find(b"\n")
                if nl < 0:
                    if len(buf) > 1024:
                        raise NtripError("protocol_error", "NTRIP caster sent a malformed chunk header.")
                    break
                line = bytes(buf[:nl]).strip().split(b";", 1)[0]
                del buf[: nl + 1]
                if not line:
                    continue  # tolerate a stray blank line between chunks
                try:
                    size = int(line, 16)
                except ValueError:
                    raise NtripError("protocol_error", "NTRIP caster sent a malformed chunk size "
                                     f"{line[:20]!r}.") from None
                if size == 0:
                    self._state = "trailer"
                else:
                    self._remaining = size
                    self._state = "data"
            elif self._state == "data":
                take = min(self._remaining, len(buf))
                out += buf[:take]
                del buf[:take]
                self._remaining -= take
                if self._remaining == 0:
                    self._state = "crlf"
            elif self._state == "crlf":
                if len(buf) < 2 and buf[:1] == b"\r":
                    break
                if buf[:2] == b"\r\n":
                    del buf[:2]
                elif buf[:1] == b"\n":
                    del buf[:1]
                else:
                    raise NtripError("protocol_error", "NTRIP caster chunk not terminated by CRLF.")
                self._state = "size"
            elif self._state == "trailer":
                nl = buf.find(b"\n")
                if nl < 0:
                    break
                line = bytes(buf[:nl]).strip()
                del buf[: nl + 1]
                if not line:
                    self._state = "done"
                    self.done = True
            else:  # done: ignore anything after the terminating chunk
                buf.clear()
        return bytes(out)


def dechunk(data: bytes) -> bytes:
    """Decode a complete chunked body (captures, tests)."""
    return ChunkedDecoder().feed(data)


async def clock_timeout(clock: Clock, aw: Awaitable[T], seconds: float) -> T:
    """Await ``aw`` but give up after ``seconds`` of *clock* time (TimeoutError)."""
    task = asyncio.ensure_future(aw)
    timer = asyncio.ensure_future(clock.sleep(seconds))
    try:
        done, _ = await asyncio.wait({task, timer}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        timer.cancel()
        raise
    timer.cancel()
    if task in done:
        return task.result()
    task.cancel()
    try:
        await task
    except (asyncio.CancelledError, Exception):
        pass
    raise TimeoutError(f"no answer within {seconds:g} s")


class NtripClient:
    """Asyncio NTRIP client; an RTCM source for :class:`~symeterd.drivers.rtcm.RtcmRelay`.

    ``gga_provider()`` returns the rover's latest GGA sentence (bytes with CRLF) or None;
    it is sent every ``cfg.gga_interval_s`` (0 = never). Reconnects with the shared back-off
    (:mod:`symeterd.drivers._policy`: 1 s doubling up to ``cfg.reconnect_max_s``; only a stream
    that ran ``STEADY_SESSION_S`` starts it again); a wrong password or missing mount point is
    an ERROR event once per outage (then retried quietly at the capped back-off).
    """

    def __init__(self, ntrip_cfg: NtripConfig, clock: Clock, gga_provider: Callable[[], bytes | None] | None = None,
                 name: str = "ntrip", connect_timeout_s: float = CONNECT_TIMEOUT_S,
                 data_timeout_s: float = DATA_TIMEOUT_S):
        self.cfg = ntrip_cfg
        self.clock = clock
        self.gga_provider = gga_provider or (lambda: None)
        self.name = name
        self.connect_timeout_s = connect_timeout_s
        self.data_timeout_s = data_timeout_s
        self.state = "idle"
        self.detail = "not started"
        self.connects = 0
        self.failures = 0
        self.bytes_in = 0
        self.gga_sent = 0
        self.gga_errors = 0  # the position provider raised (logged once, counted always)
        self.outages = Outages()  # begins at a failed session, ends when the stream starts
        self.sourcetable: list[dict] = []
        self._last_data_ns = 0
        self._emit: Callable[[Message], None] = lambda msg: None  # run()'s: the caster's bytes to the recorder

    def _raw(self, direction: str, data: bytes = b"") -> None:
        tap(self._emit, self.clock, "rtcm", direction, data)

    # ---------------------------------------------------------------- public
    async def run(self, on_data: Callable[[bytes], None], emit: Callable[[Message], None]) -> None:
        events = DriverEvents(self.clock, emit, self.name)
        self._emit = emit
        backoff = Backoff(START_S["caster"], self.cfg.reconnect_max_s, steady_s=STEADY_SESSION_S)
        while True:
            t0 = self.clock.now_ns()
            got_data = False
            try:
                got_data = await self._session(on_data, events)
                self._fail(events, "disconnected", Severity.WARNING,
                           f"NTRIP caster {self.cfg.host}:{self.cfg.port} closed the stream; reconnecting.")
            except NtripError as exc:
                self._fail(events, exc.kind, exc.severity, str(exc), **exc.data)
            except (OSError, TimeoutError, asyncio.IncompleteReadError) as exc:
                self._fail(events, "disconnected", Severity.WARNING,
                           f"NTRIP caster {self.cfg.host}:{self.cfg.port} unreachable or lost "
                           f"({exc.__class__.__name__}: {exc}); reconnecting.")
            backoff.session_ended(delivered=got_data, lasted_s=(self.clock.now_ns() - t0) / 1e9)
            self.state = "backoff"
            await self.clock.sleep(backoff.wait_s())

    def status(self) -> dict:
        return self.driver_status().as_source_dict(self.name)

    def driver_status(self) -> DriverStatus:
        age = (self.clock.now_ns() - self._last_data_ns) * 1e-9 if self._last_data_ns else float("nan")
        o = self.outages
        return DriverStatus.build(
            o, state=self.state, ok=self.state == "streaming", detail=self.detail, connected=self.state == "streaming",
            counters={"connects": self.connects, "failures": self.failures, "bytes_in": self.bytes_in,
                      "gga_sent": self.gga_sent, "gga_errors": self.gga_errors},
            # the kind of the problem that keeps the caster away ("" while streaming)
            extra={"data_age_s": age, "last_error": o.last_kind if o.active else ""})

    # ---------------------------------------------------------------- internals
    def _fail(self, events: DriverEvents, kind: str, severity: Severity, message: str, **data) -> None:
        self.failures += 1
        self.state = "disconnected"
        self.detail = message
        if self.outages.down(kind, message, self.clock.now_ns()):  # one event per problem and outage
            events(kind, severity, message, host=self.cfg.host, port=self.cfg.port, mountpoint=self.cfg.mountpoint,
                   **data)

    def _gga(self) -> bytes | None:
        try:
            gga = self.gga_provider()
        except Exception:  # a provider bug must not kill the correction stream
            self.gga_errors += 1
            if self.gga_errors == 1:
                log.exception("%s: the GGA provider failed; the caster gets no position until it works", self.name)
            return None
        if not gga:
            return None
        gga = bytes(gga)
        return gga if gga.endswith(b"\r\n") else gga.rstrip() + b"\r\n"

    async def _session(self, on_data, events: DriverEvents) -> bool:
        self.state = "connecting"
        self.detail = f"connecting to {self.cfg.host}:{self.cfg.port}/{self.cfg.mountpoint}"
        reader, writer = await clock_timeout(
            self.clock, memlink.open_connection(self.cfg.host, self.cfg.port), self.connect_timeout_s)
        got_data = False
        self._raw("open")
        try:
            gga = self._gga() if self.cfg.gga_interval_s > 0 else None
            self._raw("tx", request := build_request(self.cfg, gga=gga if self.cfg.version == 2 else None))
            writer.write(request)
            if gga and self.cfg.version == 1:
                self._raw("tx", gga)
                writer.write(gga)  # v1: GGA goes in the stream after the request header
                self.gga_sent += 1
            elif gga:
                self.gga_sent += 1
            await writer.drain()
            head, rest = await clock_timeout(self.clock, self._read_head(reader), self.connect_timeout_s)
            resp = parse_response_head(head)
            if resp.kind == "unauthorized":
                raise NtripError("unauthorized",
                                 f"NTRIP caster {self.cfg.host} rejected user '{self.cfg.user}' "
                                 f"({resp.status_line}); check ntrip.user and ntrip.password.",
                                 Severity.ERROR, status=resp.status_line)
            if resp.kind in ("sourcetable", "not_found"):
                body = rest + await self._read_rest(reader)
                self.sourcetable = parse_sourcetable(body)
                names = ", ".join(r["mountpoint"] for r in self.sourcetable[:12]) or "none listed"
                raise NtripError("no_mountpoint",
                                 f"NTRIP caster {self.cfg.host} has no mount point '{self.cfg.mountpoint}' "
                                 f"(answered {resp.status_line!r}); it offers: {names}. Fix ntrip.mountpoint.",
                                 Severity.ERROR, offered=[r["mountpoint"] for r in self.sourcetable])
            if resp.kind != "data":
                raise NtripError("refused", f"NTRIP caster {self.cfg.host} refused the request "
                                 f"({resp.status_line!r}).", Severity.ERROR, status=resp.status_line)
            self.connects += 1
            self.state = "streaming"
            self.detail = f"streaming {self.cfg.mountpoint} from {self.cfg.host}:{self.cfg.port}"
            first = self.outages.up(self.clock.now_ns()).first
            events("connected" if first else "reconnected", Severity.INFO,
                   f"NTRIP {self.cfg.mountpoint} streaming ({resp.status_line}{', chunked' if resp.chunked else ''}).",
                   status=resp.status_line, chunked=resp.chunked)
            dechunker = ChunkedDecoder() if resp.chunked else None
            self._last_data_ns = self.clock.now_ns()
            gga_task = asyncio.create_task(self._gga_loop(writer))
            watchdog = asyncio.create_task(self._data_watchdog())
            reading = asyncio.create_task(self._read_loop(reader, rest, dechunker, on_data))
            try:
                done, _ = await asyncio.wait({reading, watchdog, gga_task}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for t in (gga_task, watchdog, reading):
                    t.cancel()
                await asyncio.gather(gga_task, watchdog, reading, return_exceptions=True)
            got_data = self.bytes_in > 0
            for t in done:
                exc = t.exception()
                if exc is not None:
                    raise exc
            return got_data
        finally:
            writer.close()
            try:
                await clock_timeout(self.clock, writer.wait_closed(), 1.0)
            except (OSError, TimeoutError):
                pass

    async def _read_head(self, reader: asyncio.StreamReader) -> tuple[bytes, bytes]:
        buf = bytearray()
        while True:
            chunk = await reader.read(4096)
            self._raw("rx", chunk)
            if not chunk:
                if buf:
                    # some casters close right after a short answer (e.g. 401 without blank line)
                    return bytes(buf), b""
                raise NtripError("disconnected", f"NTRIP caster {self.cfg.host} closed the connection "
                                 "without answering.")
            buf += chunk
            if buf.startswith(b"ICY"):
                # v1: "ICY 200 OK" is followed by raw data at once (RTKLIB str2str) or by a
                # blank line first; never by headers, and the data may start with any byte
                # (RTCM 2 is printable letters), so it is never read as a header
                nl = buf.find(b"\n")
                after = bytes(buf[nl + 1:]) if nl >= 0 else b""
                if after.startswith(b"\r\n") or after.startswith(b"\n"):
                    return bytes(buf[:nl]).rstrip(), after.split(b"\n", 1)[1]
                if after and after != b"\r":  # a lone CR may still become the blank line
                    return bytes(buf[:nl]).rstrip(), after
            for sep in (b"\r\n\r\n", b"\n\n"):
                i = buf.find(sep)
                if i >= 0:
                    return bytes(buf[:i]), bytes(buf[i + len(sep):])
            if len(buf) > MAX_HEAD_BYTES:
                raise NtripError("protocol_error", f"NTRIP caster {self.cfg.host} sent no valid header.")

    async def _read_rest(self, reader: asyncio.StreamReader) -> bytes:
        try:
            data = await clock_timeout(self.clock, reader.read(65536), 2.0)
            self._raw("rx", data)
            return data
        except (OSError, TimeoutError):
            return b""

    async def _read_loop(self, reader, rest: bytes, dechunker: ChunkedDecoder | None, on_data) -> None:
        data = rest
        while True:
            if data:
                self._last_data_ns = self.clock.now_ns()
                self.bytes_in += len(data)
                body = dechunker.feed(data) if dechunker else data
                if body:
                    on_data(body)
                if dechunker is not None and dechunker.done:
                    return
            data = await reader.read(65536)
            self._raw("rx", data)
            if not data:
                return

    async def _data_watchdog(self) -> None:
        while True:
            await self.clock.sleep(min(1.0, self.data_timeout_s / 4))
            if (self.clock.now_ns() - self._last_data_ns) * 1e-9 > self.data_timeout_s:
                raise NtripError("stall", f"NTRIP caster {self.cfg.host} sent nothing for "
                                 f"{self.data_timeout_s:.0f} s; reconnecting.")

    async def _gga_loop(self, writer: asyncio.StreamWriter) -> None:
        if self.cfg.gga_interval_s <= 0:
            await asyncio.Event().wait()  # never: keep the task alive, it is cancelled with the session
        while True:
            await self.clock.sleep(self.cfg.gga_interval_s)
            gga = self._gga()
            if gga:
                self._raw("tx", gga)
                writer.write(gga)
                await writer.drain()
                self.gga_sent += 1
