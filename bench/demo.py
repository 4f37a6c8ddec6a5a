"""The whole appliance, headless: simulated seconds per wall second through the real path
(simulator -> fake devices -> TCP/pty -> drivers -> queues -> localization and mapping
threads -> SQLite), and the volume against the simulator's truth.

    .venv/bin/python bench/demo.py [--duration 60] [--scenario filling-day]

Prints the demo's JSON summary (plus peak RSS) as its last line.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from symeterd.config import load_config  # noqa: E402
from symeterd.sim.demo import run_demo  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--scenario", default=None)
    p.add_argument("--seed", type=int, default=None)
    args = p.parse_args()
    cfg = load_config(ROOT / "config.toml")
    sim = {}
    if args.scenario:
        sim["scenario"] = args.scenario
    if args.seed is not None:
        sim["seed"] = args.seed
    if sim:
        cfg = cfg.replace(sim=sim)
    with tempfile.TemporaryDirectory() as data:
        summary = asyncio.run(run_demo(cfg, headless=True, duration_s=args.duration, data_dir=data))
    summary["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    summary.pop("db", None)
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main()
