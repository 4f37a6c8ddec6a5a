"""The mount gate: a failed mount check stops the map from being trusted (docs/commissioning.md).

A wrongly mounted sensor makes a believable wrong map: heights metres off, a volume +145 %,
stored and reported as if measured. Every mount check (the IMU self-tests of the
localization thread, :mod:`.selftest`; a lidar mount check of the mapping thread) gives
results of one shape, ``{"name", "title", "state": "pending" | "pass" | "fail", "message",
"fix"}``. The gate keeps the latest result of every named check, whatever its source, and

* **pauses mapping** while any check fails: the mapper fuses no scan (and no tyre contact)
  into the silo map, so nothing of a wrong mount reaches the heights, the volume, the
  densities, the stored snapshots or the model calibration (the session's results row keeps
  no density: :mod:`symeterd.session`). It resumes when no check fails any more (a check that
  passes again after a fix at run time). Each pause is an interval ``(start_ns, end_ns)``;
  ``mapping_paused`` / ``mapping_resumed`` events say which mount and its fix;
* **holds** scans while a *start-up* check (``hold``: the IMU's gravity test, decided after
  1 s at rest) has not decided yet: the mapper keeps them aside (``HOLD_MAX_SCANS``) and fuses
  them once it passes, or discards them if it fails, so not even the first second of a wrong
  mount reaches the map;
* **warns** once per check when it is still pending ``pending_warn_s`` after the gate first
  saw it: the installer is told what the check waits for (a turn, a straight run...).

Pure and single-threaded: the mapping thread feeds it (:class:`MountChecks` messages in order
with the data, and the data's times). :meth:`MountGate.status` returns a dict built anew on
each change, safe to read from the loop thread.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Callable, Iterable

from ..messages import Event, Severity

STATES = ("pending", "pass", "fail")
#: 15 s of a lidar at 40 Hz kept aside (per lidar) while a start-up check decides: gravity (1 s at rest)
#: and the heading (1 s of straight driving: 9–10 s into the scenarios, which stand 5 s first)
HOLD_MAX_SCANS = 600
#: a start-up check still pending this long after the gate first saw it no longer holds the scans
#: (the tractor never drove straight): they are fused from then on, the check unverified, and said
HOLD_MAX_S = 120.0


@dataclass(frozen=True)
class MountChecks:
    """The latest results of one source's mount checks (``source``: "selftest" for the IMU
    self-tests, ...), put on the mapping queue in order with the poses and scans."""

    t_ns: int
    source: str
    results: tuple[dict, ...]


class SelftestFeed:
    """The localization thread's side: a :class:`MountChecks` whenever the self-tests'
    verdicts may have changed (the first message, and each ``selftest`` event), else None.
    ``results()`` reads the self-tests (``[]`` when the estimator runs none)."""

    def __init__(self, results: Callable[[], list[dict]], source: str = "selftest"):
        self._results = results
        self.source = source
        self._last: tuple | None = None

    def reset(self) -> None:
        """The next poll reports the results again (a new estimator, a new mapper's gate)."""
        self._last = None

    def poll(self, msg: object, outs: Iterable[object]) -> MountChecks | None:
        if self._last is not None and not any(isinstance(o, Event) and o.source == self.source for o in outs):
            return None
        res = tuple(dict(r) for r in self._results())
        key = tuple((r.get("name"), r.get("state"), r.get("fix")) for r in res)
        if key == self._last:
            return None
        self._last = key
        return MountChecks(int(getattr(msg, "t_ns", 0)), self.source, res)


class MountGate:
    """The latest result of every named mount check; :attr:`paused` while any fails."""

    def __init__(self, pending_warn_s: float = 180.0, hold: tuple[str, ...] = (), hold_max_s: float = HOLD_MAX_S):
        self.pending_warn_ns = int(pending_warn_s * 1e9)
        self.hold = tuple(hold)
        self.hold_max_ns = int(hold_max_s * 1e9)
        self._hold_gave_up: set[str] = set()
        self.holding = False  # a start-up check seen and still pending
        self.scans_held_dropped = 0
        self._checks: dict[str, dict] = {}  # name -> latest result (with "source")
        self._first_ns: dict[str, int] = {}  # name -> when the gate first saw it
        self._warned: set[str] = set()
        self._overdue: list[str] = []
        self.paused = False
        self._pause_start_ns: int | None = None
        self._pauses: list[tuple[int, int]] = []  # closed intervals
        self._now_ns = 0
        self._next_warn_ns: int | None = None
        self.scans_paused = 0
        self._status = self._build_status()

    # ------------------------------------------------------------------ inputs

    def update(self, source: str, results: Iterable[dict], t_ns: int, out: list) -> None:
        """The latest results of ``source``'s checks (a check absent from them is kept as it was)."""
        t_ns = int(t_ns)
        self._now_ns = max(self._now_ns, t_ns)
        for r in results:
            name, state = r.get("name"), r.get("state")
            if not name or state not in STATES:
                continue
            self._checks[name] = {"name": name, "title": r.get("title") or name, "state": state,
                                  "message": r.get("message") or "", "fix": r.get("fix") or "", "source": source,
                                  "discard_held": bool(r.get("discard_held")),
                                  "held_trusted_since_ns": r.get("held_trusted_since_ns")}
            self._first_ns.setdefault(name, t_ns)
        self._decide(t_ns, out)

    def tick(self, t_ns: int, out: list) -> None:
        """The data's time moved on (each pose): pending checks may be overdue now."""
        self._now_ns = max(self._now_ns, int(t_ns))
        if self._next_warn_ns is not None and self._now_ns >= self._next_warn_ns:
            self._decide(self._now_ns, out)

    def scan_paused(self, n: int = 1) -> None:
        """Scans the mapper did not fuse because mapping is paused."""
        self.scans_paused += n

    def held_dropped(self, n: int = 1) -> None:
        """Held scans dropped: a start-up check took longer than the hold buffer."""
        self.scans_held_dropped += n

    # ------------------------------------------------------------------ decisions

    def discard_held_before_ns(self) -> int | None:
        """A start-up check passed but says the scans held before this time were placed with a wrong
        pose (a declination error turns the filter's first heading until the GNSS course takes over);
        None: keep them all. A check that says so without a time: drop them all."""
        ts = [self._checks[n].get("held_trusted_since_ns") or (1 << 62) for n in self.hold
              if self._checks.get(n, {}).get("discard_held")]
        return max(ts) if ts else None

    def advice(self) -> list[dict]:
        """Checks that pass with a fix all the same (a declination worth correcting)."""
        return [c for c in self._checks.values() if c["state"] == "pass" and c["fix"]]

    def failed(self) -> list[dict]:
        return [c for c in self._checks.values() if c["state"] == "fail"]

    def _decide(self, t_ns: int, out: list) -> None:
        failed = self.failed()
        if failed and not self.paused:
            self.paused, self._pause_start_ns = True, t_ns
            out.append(Event(t_ns, "mapping", "mapping_paused", Severity.ERROR, self.pause_message(failed) +
                             " Scans are not fused into the silo map until the mount is right.",
                             {"checks": [c["name"] for c in failed], "fix": [c["fix"] for c in failed]}))
        elif not failed and self.paused:
            start = self._pause_start_ns if self._pause_start_ns is not None else t_ns
            self._pauses.append((start, t_ns))
            self.paused, self._pause_start_ns = False, None
            out.append(Event(t_ns, "mapping", "mapping_resumed", Severity.INFO,
                             f"Mapping resumed: every mount check passes or waits (paused {(t_ns - start) * 1e-9:.0f} s).",
                             {"paused_s": round((t_ns - start) * 1e-9, 1)}))
        self._next_warn_ns = None
        for name, c in self._checks.items():
            if c["state"] != "pending" or name in self._warned:
                continue
            due = self._first_ns[name] + self.pending_warn_ns
            if t_ns >= due:
                self._warned.add(name)
                out.append(Event(t_ns, "mapping", "mount_check_pending", Severity.WARNING,
                                 self.pending_message(c), {"check": name}))
            elif self._next_warn_ns is None or due < self._next_warn_ns:
                self._next_warn_ns = due
        self._overdue = [n for n in self._warned if self._checks[n]["state"] == "pending"]
        for n in self.hold:
            c = self._checks.get(n)
            if c is None or c["state"] != "pending" or n in self._hold_gave_up:
                continue
            due = self._first_ns[n] + self.hold_max_ns
            if t_ns >= due:
                self._hold_gave_up.add(n)
                out.append(Event(t_ns, "mapping", "mapping_hold_ended", Severity.WARNING,
                                 f"Mapping no longer waits for {c['title']} (still pending after "
                                 f"{self.hold_max_ns * 1e-9:.0f} s): scans are fused unverified. {c['message']}".strip(),
                                 {"check": n}))
            elif self._next_warn_ns is None or due < self._next_warn_ns:
                self._next_warn_ns = due
        self.holding = any(self._checks.get(n, {}).get("state") == "pending" and n not in self._hold_gave_up
                           for n in self.hold)
        self._status = self._build_status()

    @staticmethod
    def pause_message(failed: list[dict]) -> str:
        """"mapping paused: <which mount> — <fix>" for each failing check."""
        parts = [" — ".join(x for x in (c["title"], c["fix"] or c["message"]) if x) for c in failed]
        return "Mapping paused: " + "; ".join(parts) + "."

    def pending_message(self, c: dict) -> str:
        return (f"Mount check not verified after {self.pending_warn_ns * 1e-9:.0f} s: {c['title']}. "
                f"{c['message']}".strip())

    # ------------------------------------------------------------------ output

    def pauses(self) -> list[tuple[int, int | None]]:
        """Every pause as (start_ns, end_ns), the one under way with end None."""
        open_ = [(self._pause_start_ns, None)] if self._pause_start_ns is not None else []
        return [*self._pauses, *open_]

    def paused_s(self, since_ns: int | None = None, until_ns: int | None = None) -> float:
        """Seconds paused within [since_ns, until_ns] (default: all of it, up to the data's time)."""
        lo = since_ns if since_ns is not None else -(1 << 62)
        hi = until_ns if until_ns is not None else self._now_ns
        total = 0
        for a, b in self.pauses():
            b = self._now_ns if b is None else b
            total += max(0, min(b, hi) - max(a, lo))
        return total * 1e-9

    def _build_status(self) -> dict:
        failed = self.failed()
        return {
            "paused": self.paused,
            "holding": self.holding,
            "holding_for": [{k: self._checks[n][k] for k in ("name", "title", "message")}
                            for n in self.hold if self._checks.get(n, {}).get("state") == "pending"],
            "message": self.pause_message(failed) if failed else "",
            "failed": [{k: c[k] for k in ("name", "title", "message", "fix")} for c in failed],
            "pending_overdue": [{k: self._checks[n][k] for k in ("name", "title", "message")} for n in self._overdue],
            "checks": {n: c["state"] for n, c in self._checks.items()},
            "advice": [{k: c[k] for k in ("name", "title", "message", "fix")} for c in self.advice()],
            "pauses_ns": [list(p) for p in self.pauses()],
            "pending_warn_s": self.pending_warn_ns * 1e-9,
        }

    def status(self) -> dict:
        """What the dashboard and the session read (any thread): a dict of its own."""
        return {**self._status, "paused_s": round(self.paused_s(), 1), "scans_paused": self.scans_paused,
                "scans_held_dropped": self.scans_held_dropped}


__all__ = ["HOLD_MAX_SCANS", "MountChecks", "MountGate", "SelftestFeed"]


class GatedScans:
    """The mapper's side of the gate: which scans may be fused now. While a check fails a scan
    is counted and dropped; while a start-up check decides it is kept aside (up to
    ``HOLD_MAX_SCANS``, oldest dropped) and released once the check decides. A lidar mount
    check of the mapping thread is heard here whenever its verdict or fix changes."""

    def __init__(self, gate: MountGate, counters: dict[str, int], lidars: int = 1):
        self.gate = gate
        self.max_held = HOLD_MAX_SCANS * max(1, int(lidars))
        self._counters = counters  # the mapper's: scans_paused, scans_held_dropped
        self._held: collections.deque = collections.deque()  # (scan, points)
        self._heard: dict[str, tuple] = {}  # what the gate last heard of each lidar check

    def admit(self, scan, points) -> bool:
        """Whether ``scan`` (its points) may be fused now; else it is paused or held."""
        if self.gate.paused:  # a mount check fails: nothing of this scan reaches the map
            self._counters["scans_paused"] += 1
            self.gate.scan_paused()
            return False
        if self.gate.holding:
            if len(self._held) >= self.max_held:
                self._held.popleft()
                self._counters["scans_held_dropped"] += 1
                self.gate.held_dropped()
            self._held.append((scan, points))
            return False
        return True

    def release(self) -> list:
        """After a verdict: the held (scan, points) to fuse now — all of them once the start-up
        checks passed, none while they still decide or when one failed (then counted paused)."""
        if not self._held or self.gate.holding:
            return []
        held, self._held = list(self._held), collections.deque()
        before = self.gate.discard_held_before_ns()
        if before is not None:  # passed, but the scans held before then were placed with a wrong heading
            drop = [h for h in held if int(h[0].t_ns) < before]
            held = [h for h in held if int(h[0].t_ns) >= before]
            self._counters["scans_held_dropped"] += len(drop)
            self.gate.held_dropped(len(drop))
        if self.gate.paused:
            self._counters["scans_paused"] += len(held)
            self.gate.scan_paused(len(held))
            return []
        return held

    def release_at_end(self) -> list:
        """The data ended (a run's or a session's end) while a start-up check still decides and
        none fails: the held (scan, points) to fuse now, the check unverified (a short run that
        never drove straight would otherwise keep no map at all; a failed check drops them)."""
        if not self._held or self.gate.paused or not self.gate.holding:
            return []
        held, self._held = list(self._held), collections.deque()
        self._counters["scans_held_fused_unverified"] += len(held)
        return held

    def clear(self) -> None:
        self._held.clear()

    def hear(self, check, t_ns: int, out: list) -> None:
        """A lidar mount check (:class:`~.lidar_mount.LidarMountCheck`) after a scan: the gate
        hears its results when they changed (a failed lidar mount pauses the map like an IMU one)."""
        res = check.results()
        key = tuple((r["name"], r["state"], r["fix"]) for r in res)
        if self._heard.get(check.name) != key:
            self._heard[check.name] = key
            self.gate.update(f"lidar:{check.name}", res, t_ns, out)


def gate_alerts(status: dict) -> list[dict]:
    """The tablet's alerts of a :meth:`MountGate.status`: mapping paused (error), scans lost
    while a start-up check decides, checks still pending past their time (warnings)."""
    out = []
    if status.get("paused"):
        out.append({"kind": "mapping_paused", "severity": "error", "message": status["message"]})
    if status.get("holding") and status.get("scans_held_dropped"):  # waiting longer than its buffer: scans lost
        waits = "; ".join(f"{c['title']}. {c['message']}" for c in status.get("holding_for", ()))
        out.append({"kind": "mapping_held", "severity": "warning", "message": f"Mapping waits for the mount check: {waits}"})
    for c in status.get("advice", ()):
        out.append({"kind": f"mount_advice_{c['name']}", "severity": "warning",
                    "message": f"{c['title']}: {c['message']} Fix: {c['fix']}."})
    for c in status.get("pending_overdue", ()):
        out.append({"kind": f"mount_unverified_{c['name']}", "severity": "warning",
                    "message": f"Mount not verified: {c['title']}. {c['message']}".strip()})
    return out


def run_summary(status: dict) -> dict:
    """The mount checks' part of a headless run's JSON summary (the demo's, the replay's), from
    the daemon's status: each check's verdict and whether a failed one kept scans out of the map."""
    gate = status["mount_gate"]
    return {"selftests": {t["name"]: t["state"] for t in status["selftests"]},
            "mapping_paused": gate["paused_s"] > 0 or gate["paused"],
            "mapping_paused_s": gate["paused_s"], "scans_paused": gate["scans_paused"]}
