"""Recorder of decoded IMU and GNSS messages, for `symeterd calibrate` and replay.

One JSON object per line (gzip-compressed), ``{"k": "imu", ...}`` / ``{"k": "gnss", ...}``
with the message's fields (arrays as lists, NaN as null). Written from the daemon's loop
thread (``add`` only appends to a buffer; every ``FLUSH_EVERY`` messages the buffer is
compressed and written: ~1 ms per second of data, negligible next to the drivers).
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..messages import FixType, GnssFix, ImuSample

FLUSH_EVERY = 500


def _clean(v):
    if isinstance(v, np.ndarray):
        return [None if not math.isfinite(x) else float(x) for x in v.tolist()]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, FixType):
        return int(v)
    return v


def encode(msg) -> dict | None:
    if isinstance(msg, ImuSample):
        d = {"k": "imu"}
    elif isinstance(msg, GnssFix):
        d = {"k": "gnss"}
    else:
        return None
    for f in dataclasses.fields(msg):
        d[f.name] = _clean(getattr(msg, f.name))
    return d


def _arr(v):
    return None if v is None else np.array([math.nan if x is None else x for x in v], dtype=float)


def decode(d: dict):
    k = d.pop("k")
    if k == "imu":
        for name in ("acc_mps2", "gyro_radps", "mag", "quat_enu_wxyz"):
            d[name] = _arr(d.get(name))
        return ImuSample(**d)
    if k == "gnss":
        d["fix"] = FixType(int(d["fix"]))
        for key, v in list(d.items()):
            if v is None:
                d[key] = math.nan
        return GnssFix(**d)
    raise ValueError(f"unknown record kind {k!r}")


class Recorder:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = gzip.open(self.path, "wt", encoding="utf-8")
        self._buf: list[str] = []
        self.count = 0

    @classmethod
    def in_dir(cls, directory: str | Path) -> "Recorder":
        return cls(Path(directory) / time.strftime("drive-%Y%m%d-%H%M%S.jsonl.gz"))

    def add(self, msg) -> None:
        d = encode(msg)
        if d is None:
            return
        self._buf.append(json.dumps(d, separators=(",", ":")))
        self.count += 1
        if len(self._buf) >= FLUSH_EVERY:
            self.flush()

    def flush(self) -> None:
        if self._buf:
            self._f.write("\n".join(self._buf) + "\n")
            self._buf = []

    def close(self) -> None:
        self.flush()
        self._f.close()


def read(path: str | Path) -> Iterator:
    """The recorded messages in order."""
    with gzip.open(path, "rt", encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if line:
                yield decode(json.loads(line))
