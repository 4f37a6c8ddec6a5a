"""Power cuts of a live demo session: ``kill -9`` at random moments of a real
``symeterd demo --session --data-dir D`` subprocess (wall clock), each followed by a restart of
the same command on ``D``.

    .venv/bin/python bench/powercut.py [--cuts 5] [--min-s 8] [--max-s 25] [--seed 1] [--warmup-s 0]

Each cut comes after a checkpoint of the running process beyond its first keyframe (the
session's first keyframe, or the one a restart writes), then ``--min-s``..``--max-s`` wall s
later. Per cut, just before the kill: the session id, the volume and the sum of the pass counts
the dashboard shows (``/api/status``, ``/api/map``) and the newest data the map holds
(``/api/status`` ``clock.map_newest_s``, the session's clock: virtual, paced to the wall clock,
so it runs behind it on a loaded machine); then ``kill -9``; ``PRAGMA integrity_check`` on the
database; the map work lost (``map_lost_s``, target <= 10: the session time from the newest
data in the last checkpoint committed to the newest data in the map at the kill; the same
process's clock, as the cut waits for one of its checkpoints; ``map_lost_wall_s``: wall time
from that checkpoint's commit to the kill; ``kill_lag_ms``: wall time between the figures read
and the kill, the work of which is not counted); the restart's first published map: ``resumed`` (same session id), the
volume and pass-count differences against the moment before the kill (the passes summed over
the dashboard's map: block minima where it decimates the grid), and the gap the ``resumed``
event reports. The simulated world restarts with the demo (its tractor starts its
route again), so only the first map after the restart is compared. One JSON line per cut on
stderr; the last line on stdout is JSON with the worst of each.
"""

from __future__ import annotations

import argparse
import base64
import json
import random
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url: str):
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def wait(pred, timeout_s: float, proc: subprocess.Popen, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the demo exited ({what}): {proc.stderr.read()[-1500:]}")
        try:
            got = pred()
        except (OSError, ValueError, KeyError, TypeError):
            got = None
        if got:
            return got
        time.sleep(0.1)
    raise RuntimeError(f"timed out: {what}")


def passes_sum(base: str) -> int:
    m = get(base + "/api/map")
    return int(np.frombuffer(base64.b64decode(m["passes"]["data"]), dtype=np.uint8).sum(dtype=np.int64))


def live_figures(base: str) -> dict | None:
    s = get(base + "/api/status")
    if not s.get("session") or not s.get("volume"):
        return None
    return {"session_id": s["session"]["id"], "volume_m3": s["volume"]["volume_m3"], "passes": passes_sum(base),
            "events": s["events"], "map_newest_s": s["clock"]["map_newest_s"]}


def last_checkpoint(db: Path) -> dict | None:
    """The newest checkpoint: its map's newest data (session clock s) and its commit (wall s)."""
    with sqlite3.connect(db, timeout=10) as c:
        row = c.execute("select t_ns, wall_ns from checkpoints order by id desc limit 1").fetchone()
    return None if row is None else {"t_s": row[0] * 1e-9, "wall_s": row[1] * 1e-9}


def checkpointed_since(db: Path, wall_s: float) -> bool:
    """A checkpoint committed after ``wall_s`` beyond the first one then (a delta after the
    keyframe a session's start or a restart writes)."""
    if not db.exists():
        return False
    with sqlite3.connect(db, timeout=10) as c:
        n, deltas = c.execute("select count(*), coalesce(sum(keyframe = 0), 0) from checkpoints where wall_ns > ?",
                              [int(wall_s * 1e9)]).fetchone()
    return n >= 2 or deltas >= 1


def integrity(db: Path) -> bool:
    with sqlite3.connect(db, timeout=10) as c:
        return c.execute("pragma integrity_check").fetchone()[0] == "ok"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cuts", type=int, default=5)
    p.add_argument("--min-s", type=float, default=8.0, help="shortest run between a (re)start's map and the cut")
    p.add_argument("--max-s", type=float, default=25.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--warmup-s", type=float, default=0.0, help="wall seconds of session before the first cut")
    args = p.parse_args()
    rng = random.Random(args.seed)
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="symeter-powercut-") as tmp:
        tmp = Path(tmp)
        cfg = tmp / "config.toml"
        cfg.write_text(f"[web]\nview3d = false\nport = {port}\n")
        data = tmp / "data"
        db = data / "symeter.sqlite"
        cmd = [sys.executable, "-m", "symeterd", "demo", "--session", "--config", str(cfg), "--data-dir", str(data)]
        base = f"http://127.0.0.1:{port}"
        cuts = []
        first_sid = None
        t_start = time.time()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            wait(lambda: live_figures(base), 300, proc, "a first map")
            time.sleep(args.warmup_s)
            for i in range(args.cuts):
                wait(lambda: checkpointed_since(db, t_start), 300, proc, "a checkpoint beyond this run's keyframe")
                time.sleep(rng.uniform(args.min_s, args.max_s))
                wait(lambda: live_figures(base), 120, proc, "the map before the cut")
                t_read = time.time()
                before = live_figures(base)  # read right before the kill: its clock is the kill's
                first_sid = first_sid or before["session_id"]
                proc.send_signal(signal.SIGKILL)
                t_kill = time.time()
                proc.wait(timeout=30)
                ok = integrity(db)
                ck = last_checkpoint(db)
                t_start = time.time()
                proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                after = wait(lambda: live_figures(base), 300, proc, "the map after the restart")
                gap = [e for e in after["events"] if e["kind"] == "resumed"]
                cut = {"cut": i + 1, "resumed": after["session_id"] == before["session_id"] == first_sid,
                       "integrity_ok": ok,
                       "map_lost_s": None if ck is None else round(before["map_newest_s"] - ck["t_s"], 2),
                       "map_lost_wall_s": None if ck is None else round(t_kill - ck["wall_s"], 2),
                       "kill_lag_ms": round((t_kill - t_read) * 1e3, 1),
                       "volume_before_m3": round(before["volume_m3"], 2), "volume_after_m3": round(after["volume_m3"], 2),
                       "volume_diff_pct": round(100 * abs(after["volume_m3"] - before["volume_m3"]) /
                                                max(before["volume_m3"], 1e-9), 3),
                       "passes_before": before["passes"], "passes_after": after["passes"],
                       "passes_diff": after["passes"] - before["passes"],
                       "gap_s": float(m.group(1)) if gap and (m := re.search(r"gap of (\d+) s", gap[-1]["message"]))
                       else None}
                cuts.append(cut)
                print(json.dumps(cut), file=sys.stderr, flush=True)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
        with sqlite3.connect(db) as c:
            sessions = c.execute("select count(*) from sessions").fetchone()[0]
    lost = [c["map_lost_s"] for c in cuts if c["map_lost_s"] is not None]
    lost_wall = [c["map_lost_wall_s"] for c in cuts if c["map_lost_wall_s"] is not None]
    print(json.dumps({
        "cuts": len(cuts), "resumed_all": all(c["resumed"] for c in cuts), "sessions": sessions,
        "integrity_ok_all": all(c["integrity_ok"] for c in cuts),
        "map_lost_s_max": max(lost) if lost else None,
        "map_lost_wall_s_max": max(lost_wall) if lost_wall else None,
        "kill_lag_ms_max": max(c["kill_lag_ms"] for c in cuts) if cuts else None,
        "volume_diff_pct_max": max(c["volume_diff_pct"] for c in cuts) if cuts else None,
        "passes_diff_min": min(c["passes_diff"] for c in cuts) if cuts else None,
        "passes_diff_max": max(c["passes_diff"] for c in cuts) if cuts else None,
    }, sort_keys=True))


if __name__ == "__main__":
    main()
