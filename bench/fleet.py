"""Several tractors on one silo (docs/fleet.md): 1, 2 and 3 headless filling-day demos in one
process, each its own daemon, fake devices and simulator of the same world (one seed), the
drivers following their guidance cues ([sim] drive = "cue": the fleet's guidance keeps them
on different lanes), [fleet] on, a real Mosquitto on loopback. Tractor t2's link goes through
a relay that is cut for ``--cut-s`` of its simulated time; the broker is restarted once.

    PYTHONPATH=$PWD nice -n 10 .venv/bin/python bench/fleet.py [--sim-s 600] [--tractors 1,2,3]

Each demo runs on its own virtual clock (as fast as the machine allows); the links' rounds
follow those clocks (a round every fleet.publish_s of simulated time), so a link's bytes per
simulated second are its load when packing in real time. The worlds are copies: a tractor's
lidar does not see the others' tyres sink (its world has only its own tractor), so the truth
of the merged map is built from all of them: passes, the sum of every world's passes (each
counts only its own tractor's tyres); heights, the mean of the worlds' surfaces.

Last line, one JSON object (the issue's figures of the largest fleet run; ``runs`` has each):
  pass_count_exact_pct        merged passes vs all tyres' truth, on the cells anyone drove over
                              away from tyre edges (bench/compaction.py's rule)
  height_rmse_m               merged heights vs the truth, interior cells seen; and the single
                              tractor's figure as ``height_rmse_m_single``
  maps_identical_after_heal   every tractor's merged map equal cell for cell once the runs ended
  heal_s                      wall seconds from the relay's heal until t2 held every tile t1 had
                              sent by then
  link_kbit_s_per_tractor     mean of the tractors' payload + topic bytes sent per simulated second
  broker_restart_lost_updates tiles one tractor sent that another does not hold in its newest version
                              once every tractor's run ended and the links settled (``converge_s``:
                              wall seconds from the end of the runs to equal states; None: not
                              within 300 s)

Each run's line also has, per tractor, ``kbit_s_by_kind`` (its bytes by kind of topic: surface,
passes and compaction tiles, status, pose, members), ``repair_buckets`` (buckets of another's
tiles it took again: what the broker had dropped, docs/fleet.md "Repair"), ``tiles_merged``
and ``end`` (its outbox, link and deltas held when the run was scored). The broker has
Mosquitto's default queue for one client (``max_queued_messages`` 1000), not the shipped 20000.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import getpass
import importlib.util
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from symeterd.config import load_config  # noqa: E402
from symeterd.fleet import wire  # noqa: E402
from symeterd.fleet.merge import views_equal  # noqa: E402
from symeterd.sim.demo import run_demo  # noqa: E402
from symeterd.sim.devices.link_relay import LinkRelay  # noqa: E402

_spec = importlib.util.spec_from_file_location("bench_compaction", ROOT / "bench" / "compaction.py")
_compaction = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_compaction)
edge_free = _compaction._edge_free

TARGETS = {"pass_count_exact_pct": (">=", 98.0), "link_kbit_s_per_tractor": ("<=", 200.0),
           "broker_restart_lost_updates": ("<=", 0), "maps_identical_after_heal": ("==", True)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Broker:
    def __init__(self, tmp: Path, users: list[str]):
        self.tmp, self.port = tmp, free_port()
        pw = tmp / "passwd"
        for i, user in enumerate(users):
            subprocess.run(["mosquitto_passwd", *(["-c"] if i == 0 else []), "-b", str(pw), user, "pw"], check=True)
        (tmp / "db").mkdir(exist_ok=True)
        self.conf = tmp / "mosquitto.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous false\npassword_file {pw}\n"
                             f"acl_file {ROOT / 'packaging' / 'mosquitto' / 'symeter.acl'}\n"
                             f"persistence true\npersistence_location {tmp / 'db'}/\n"
                             f"user {getpass.getuser()}\nlog_dest none\n")
        self.proc = None

    async def start(self) -> None:
        self.proc = subprocess.Popen([shutil.which("mosquitto") or "/usr/sbin/mosquitto", "-c", str(self.conf)])
        for _ in range(500):
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), 0.1):
                return
            await asyncio.sleep(0.02)
        raise RuntimeError("mosquitto did not listen")

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None


async def fleet_run(n: int, sim_s: float, cut_s: float, base_cfg, tmp: Path) -> dict:
    names = [f"t{i + 1}" for i in range(n)]
    broker = Broker(tmp, names)
    await broker.start()
    relay = await LinkRelay(broker.port).start()  # t2's Wi-Fi
    (tmp / "pw").write_text("pw\n")
    daemons: dict[str, object] = {}
    sims: dict[str, object] = {}
    done = asyncio.Event()
    finished: set[str] = set()
    marks: dict = {"heal_s": None}

    def cfg_of(name: str):
        port = relay.port if name == "t2" else broker.port
        return base_cfg.replace(sim=dict(drive="cue"), fleet=dict(
            enabled=True, tractor=name, broker_port=port, password_file=str(tmp / "pw"), reconnect_max_s=0.5))

    async def observe(name: str, daemon) -> None:
        daemons[name] = daemon
        if name not in ("t1", "t2"):
            return
        clock = daemon.clock
        t0 = clock.now_ns()

        def at(frac: float) -> int:
            return t0 + int(frac * sim_s * 1e9)

        if name == "t1":  # the broker restart, at 60 % of t1's run
            await _until(clock, at(0.6))
            broker.stop()
            await asyncio.sleep(0.5)
            await broker.start()
            return
        cut0 = t0 + int(0.3 * sim_s * 1e9)
        await _until(clock, cut0)
        relay.set_cut(True)
        await _until(clock, cut0 + int(min(cut_s, 0.25 * sim_s) * 1e9))
        relay.set_cut(False)
        healed = time.monotonic()
        t1 = daemons["t1"].fleet_link
        want = {k: d.version for k, d in t1.diff.sent.items()}  # what t1 had sent by the heal
        me = daemon.fleet_link
        while True:
            held = {(d.layer, d.tile): d.version for d in me.fleet.state if d.source == "t1"}
            if all(held.get(k, (0,)) >= v for k, v in want.items()):
                marks["heal_s"] = round(time.monotonic() - healed, 2)
                return
            await asyncio.sleep(0.05)

    async def linger(name: str, daemon, sim) -> None:
        sims[name] = sim
        await daemon.fleet_link.publish_round()  # the run's last changes go out
        finished.add(name)
        if len(finished) == n:
            done.set()
        await done.wait()
        t_done = time.monotonic()
        deadline = t_done + 300  # a bound on waiting: on a loaded machine a catch-up is slow
        while time.monotonic() < deadline:  # every outbox acknowledged, every state equal
            links = [d.fleet_link for d in daemons.values()]
            if all(not lk.outbox and lk.connected for lk in links) and \
                    len({lk.fleet.state.digest() for lk in links}) == 1:
                marks.setdefault("converge_s", round(time.monotonic() - t_done, 2))
                break
            await asyncio.sleep(0.1)
        await asyncio.sleep(0.5)

    t_wall = time.monotonic()
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    try:
        results = await asyncio.gather(*(run_demo(
            cfg_of(name), headless=True, duration_s=sim_s,
            observe=lambda d, name=name: observe(name, d),
            linger=lambda d, s, name=name: linger(name, d, s)) for name in names))
    finally:
        relay.close()
        broker.stop()
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    links = {name: daemons[name].fleet_link for name in names}
    views = {name: lk.fleet.view() for name, lk in links.items()}
    ref = views["t1"]
    identical = all(views_equal(ref, v) for v in views.values())
    lost = 0
    for name, lk in links.items():
        for (layer, tile), d in lk.diff.sent.items():
            for other, ol in links.items():
                if other != name:
                    held = ol.fleet.state.get(name, layer, tile)
                    lost += held is None or held.version < d.version
    g = sims["t1"].grid
    truth_p = sum(s.truth.passes_grid().astype(np.int32) for s in sims.values())
    meas_p = ref["passes"].astype(np.int32)
    driven = (truth_p > 0) | (meas_p > 0)
    core = driven & edge_free(truth_p)
    exact = float(100.0 * np.mean(meas_p[core] == truth_p[core])) if core.any() else None
    truth_z = np.mean([s.truth.surface_z_grid() for s in sims.values()], axis=0)
    inside = g.inside_mask() & np.isfinite(ref["height_m"])
    rmse = float(np.sqrt(np.mean((ref["height_m"][inside] - truth_z[inside]) ** 2))) if inside.any() else None
    kbit = [8 * (lk.counts["bytes_published"] + lk.counts["published"] * 60) / 1000 / sim_s for lk in links.values()]
    return {"tractors": n, "sim_s": sim_s, "pass_count_exact_pct": None if exact is None else round(exact, 2),
            "height_rmse_m": None if rmse is None else round(rmse, 4), "maps_identical_after_heal": identical,
            "heal_s": marks["heal_s"], "link_kbit_s_per_tractor": round(float(np.mean(kbit)), 1),
            "broker_restart_lost_updates": int(lost), "converge_s": marks.get("converge_s"),
            "shares": links["t1"].fleet.contributions(), "wall_s": round(time.monotonic() - t_wall, 1),
            "cpu_s": round(cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime, 1),
            "disconnects": {k: lk.counts.get("disconnects", 0) for k, lk in links.items()},
            # per tractor: what its bytes were (kbit per simulated second, payload + topic), the
            # buckets it took again (repair), what it merged, its outbox and link at the end
            "kbit_s_by_kind": {k: {c[6:]: round(8 * v / 1000 / sim_s, 1) for c, v in sorted(lk.counts.items())
                                   if c.startswith("bytes_") and c != "bytes_published"} for k, lk in links.items()},
            "repair_buckets": {k: lk.counts.get("repair_buckets", 0) for k, lk in links.items()},
            "tiles_merged": {k: lk.counts.get("tiles_merged", 0) for k, lk in links.items()},
            "end": {k: {"outbox": len(lk.outbox), "connected": lk.connected, "deltas": len(lk.fleet.state)}
                    for k, lk in links.items()},
            "volume_error_pct": [r.get("volume_error_pct") for r in results]}


async def _until(clock, t_ns: int) -> None:
    while clock.now_ns() < t_ns:
        await asyncio.sleep(0.02)


async def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim-s", type=float, default=600.0)
    ap.add_argument("--cut-s", type=float, default=60.0)
    ap.add_argument("--tractors", default="1,2,3")
    args = ap.parse_args()
    base = load_config(ROOT / "config.toml")
    runs = []
    for n in (int(x) for x in args.tractors.split(",")):
        tmp = Path(tempfile.mkdtemp(prefix=f"fleet_bench_{n}_"))
        try:
            runs.append(await fleet_run(n, args.sim_s, args.cut_s, base, tmp))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        print(json.dumps(runs[-1]), flush=True)
    single = next((r for r in runs if r["tractors"] == 1), None)
    fleet = max(runs, key=lambda r: r["tractors"])
    out = {k: fleet[k] for k in ("pass_count_exact_pct", "height_rmse_m", "maps_identical_after_heal", "heal_s",
                                 "link_kbit_s_per_tractor", "broker_restart_lost_updates")}
    out["height_rmse_m_single"] = single["height_rmse_m"] if single else None
    out["sim_s"], out["load_avg_1m"] = args.sim_s, round(os.getloadavg()[0], 2)
    out["runs"] = [{k: r[k] for k in r if k != "shares"} for r in runs]
    print(json.dumps(out))


if __name__ == "__main__":
    asyncio.run(main())
