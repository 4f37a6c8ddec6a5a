"""The lidar's self-consistency where it sees the same ground twice (issue 17; docs/mapping.md,
"Lidar mount check", the overlap of passes).

The tyre-track reference of :mod:`.lidar_mount` carries the ruts' offset on forage (the tyres
bridge them: a correct mount reads 4–7 cm high there), which keeps its forage tolerances wide.
Two lidar readings of the same ground carry no such offset: a mount error x = (pitch rad, roll
rad, height m; configured − true) reads a site height J·x too high (``mount_jacobian``'s site-z
rows), so two readings of one cell from different places differ by (J₁ − J₂)·x, whatever the
ground's texture and sinking.

On the packing pattern the tractor keeps facing the back wall, up the lane forwards and down it
in reverse, and moves over a lane between runs; its scan line spans the silo's width, so every
cell is seen from every lane:

* a roll error ε reads ε·y (y the cell's offset across the tractor), so a cell seen from two
  lanes d apart disagrees by ε·d: 1° over a 2 m lane change is 3.5 cm, on every cell of the
  scan line;
* a pitch error δ reads −δ·a (a the cell's distance ahead of the lidar, 5.4 m on level ground,
  3.8 m up a 1:4 ramp, 9.5 m looking down one): the same cell seen from the heap's ramp and
  from its top, or from beside a ridge, disagrees by δ·Δa;
* a height error reads the same from everywhere: it cancels; it is the tyre reference's part.

A sample is one scan's cells in one band across the tractor (``BANDS_M``) against the same cells'
last reading from elsewhere (``MIN_DJ_*``: the geometry changed) that no tyre has driven over
since (the tyres sink the forage) and at most ``WINDOW_S`` old (new loads, settling): the mean
of J₁ − J₂ and the median height difference. ``fit_overlap`` fits pitch and roll (robust, with
the samples' correlation counted as :mod:`.lidar_mount` counts it).
"""

from __future__ import annotations

import math

import numpy as np

from .robust_fit import huber_fit

CELL_M = 0.2  # the cells compared (texture and slope inside a cell read as a difference)
#: a cell's reading counts when its median return is this near the cell's centre: forwards the
#: scan line first touches a cell's near edge, in reverse its far edge, and on the heap's 1:4
#: flanks a 0.2 m cell's edges are 5 cm apart in height, which would read as a pitch error
#: (0.1 m: a 1° verdict at about 50 s with exact poses; 0.07 m: 80 s)
NEAR_M = 0.1
WINDOW_S = 120.0  # a reading this old is no reference (a load tipped, strips spread, settling)
MIN_DJ_ROLL_M = 0.5  # the cross offset changed by this much between the two readings (a lane change)
MIN_DJ_PITCH_M = 0.3  # or the distance ahead by this much (ramp, ridge)
MAX_DIFF_M = 0.08  # a cell that changed more than this between readings was loaded or spread (0.3 m strips)
MIN_CELLS = 8  # cells of a band compared (over one or more scans) that make a sample
BANDS_M = (-4.0, -2.0, -0.7, 0.7, 2.0, 4.0)  # bands across the tractor (vehicle y): the roll lever differs
DRIVEN_PAD_M = 0.45  # a cell within this of a rear tyre's contact was driven over (tyre 0.65 m wide)
HUBER_M = 0.03
CORRELATED_SAMPLES = 5  # consecutive sampled scans see neighbouring cells: this many count as one
PRIOR_PITCH_DEG = 10.0
PRIOR_ROLL_DEG = 10.0
MAX_SAMPLES = 6000
#: the pose's height error is common to a stretch of scans (the RTK height wanders over
#: seconds): every this many seconds of samples share one, which does not average down over
#: cells. On one lane change (all cells 1.4 m further across) a 1 cm height difference between
#: the passes is 0.4° of roll: the fit's σ has this floor (fit_overlap)
POSE_BLOCK_S = 10.0
WALL_CLEAR_M = 0.5  # cells this near a wall face are left out: its face and top leak into them


def off_the_walls(grid, margin_m: float = WALL_CLEAR_M):
    """site (E, N) -> whether the ground there is clear of the silo's walls (``grid``: a
    :class:`~symeterd.geo.SiloGrid`): between them, or on the apron before them."""

    def inner(en: np.ndarray) -> np.ndarray:
        uv = grid.site_to_silo(en)
        return (np.abs(uv[..., 1]) < grid.width_m / 2 - margin_m) & (uv[..., 0] < grid.length_m - margin_m)

    return inner


class OverlapSamples:
    """Readings of the lidar's ground by cell and the differences between two readings of one
    cell from different places; ``add_scan`` returns the samples it made."""

    def __init__(self, cell_m: float = CELL_M, window_s: float = WINDOW_S):
        self.cell_m = cell_m
        self.window_ns = int(window_s * 1e9)
        self._seen: dict[tuple[int, int], tuple] = {}  # cell -> (t, E, N, z of its median return, J_pitch, J_roll)
        self._driven: dict[tuple[int, int], int] = {}  # cell -> last time a rear tyre stood in it
        self._pruned_ns = 0
        self.J = np.zeros((MAX_SAMPLES, 2))
        self.r = np.zeros(MAX_SAMPLES)
        self.up_std = np.zeros(MAX_SAMPLES)  # the poses' height 1σ of each sample's difference
        self.t_ns = np.zeros(MAX_SAMPLES, dtype=np.int64)
        self.n = 0  # samples ever taken (ring index n % MAX_SAMPLES)
        self._bands: list[list] = [[] for _ in BANDS_M[1:]]  # cells compared, per band, not yet a sample

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        m = min(self.n, MAX_SAMPLES)
        return self.J[:m], self.r[:m]

    def pose_blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """Per ``POSE_BLOCK_S`` of samples: their mean J and the poses' height 1σ of a
        difference (``fit_overlap``'s floor)."""
        m = min(self.n, MAX_SAMPLES)
        if m == 0:
            return np.zeros((0, 2)), np.zeros(0)
        b = self.t_ns[:m] // int(POSE_BLOCK_S * 1e9)
        keys, inv = np.unique(b, return_inverse=True)
        cnt = np.bincount(inv).astype(float)
        Jb = np.column_stack([np.bincount(inv, self.J[:m, k]) / cnt for k in range(2)])
        return Jb, np.bincount(inv, self.up_std[:m]) / cnt

    def on_contacts(self, t_ns: int, xy: np.ndarray) -> None:
        """The rear tyres' contacts (site E, N) of one pose: their cells are driven over."""
        c = self.cell_m
        pad = DRIVEN_PAD_M
        for x, y in np.asarray(xy, dtype=float).tolist():
            for i in range(math.floor((x - pad) / c), math.floor((x + pad) / c) + 1):
                for j in range(math.floor((y - pad) / c), math.floor((y + pad) / c) + 1):
                    self._driven[(i, j)] = t_ns

    def add_scan(self, t_ns: int, p_S: np.ndarray, J: np.ndarray, y_V: np.ndarray, up_std_m: float = 0.0) -> int:
        """One scan's ground returns: site points ``p_S`` (N, 3), their site-z mount rows ``J``
        (N, ≥2: pitch, roll per radian) and cross offsets ``y_V`` (vehicle frame, m), the pose's
        height 1σ. Returns the samples made."""
        if len(p_S) == 0:
            return 0
        keys = np.floor(p_S[:, :2] / self.cell_m).astype(np.int64)
        order = np.lexsort((p_S[:, 2], keys[:, 1], keys[:, 0]))
        k = keys[order]
        new = np.ones(len(k), dtype=bool)
        new[1:] = np.any(k[1:] != k[:-1], axis=1)
        starts = np.flatnonzero(new)
        ends = np.append(starts[1:], len(k))
        mid = order[(starts + ends - 1) // 2]  # the median return of each cell
        pt = p_S[mid]
        cnt = ends - starts
        Jp = np.add.reduceat(J[order, 0], starts) / cnt
        Jr = np.add.reduceat(J[order, 1], starts) / cnt
        yc = np.add.reduceat(y_V[order], starts) / cnt
        cells = [tuple(x) for x in k[starts].tolist()]
        made = 0
        diffs: list[tuple[float, float, float, float, float]] = []  # (y, dJp, dJr, dz, pose height σ of dz)
        old = t_ns - self.window_ns
        seen, driven = self._seen, self._driven
        half = 0.5 * self.cell_m
        for c, (x, yy, z), jp, jr, y, m in zip(cells, pt.tolist(), Jp.tolist(), Jr.tolist(), yc.tolist(), cnt.tolist()):
            if m < 2 or math.hypot(x - (c[0] * self.cell_m + half), yy - (c[1] * self.cell_m + half)) > NEAR_M:
                continue  # a reading off the cell's centre: on a 1:4 ramp 0.1 m is 2.5 cm of height
            prev = seen.get(c)
            if prev is not None and prev[0] >= old and driven.get(c, -1) < prev[0]:
                djp, djr = jp - prev[4], jr - prev[5]
                if abs(djr) >= MIN_DJ_ROLL_M or abs(djp) >= MIN_DJ_PITCH_M:
                    dz = z - prev[3]
                    if abs(dz) <= MAX_DIFF_M:
                        diffs.append((y, djp, djr, dz, math.hypot(up_std_m, prev[6])))
                    seen[c] = (t_ns, x, yy, z, jp, jr, up_std_m)  # the newer reading is the reference from now on
                continue  # the same place again (the same pass): the first reading stays
            seen[c] = (t_ns, x, yy, z, jp, jr, up_std_m)
        if diffs:
            d = np.array(diffs)
            band = np.searchsorted(BANDS_M, d[:, 0]) - 1
            for b in range(len(BANDS_M) - 1):
                got = d[band == b]
                if len(got) == 0:
                    continue
                buf = self._bands[b]
                buf.extend(got.tolist())
                if len(buf) >= MIN_CELLS:  # one sample of the band's cells compared since its last
                    a = np.array(buf)
                    i = self.n % MAX_SAMPLES
                    self.J[i] = a[:, 1:3].mean(axis=0)
                    self.r[i] = float(np.median(a[:, 3]))
                    self.up_std[i] = float(np.mean(a[:, 4]))
                    self.t_ns[i] = t_ns
                    self.n += 1
                    made += 1
                    buf.clear()
        if t_ns - self._pruned_ns > self.window_ns:  # bounded: drop what no scan may use
            self._seen = {k: v for k, v in seen.items() if v[0] >= old}
            self._driven = {k: v for k, v in driven.items() if v >= old}
            self._pruned_ns = t_ns
        return made


def fit_overlap(J: np.ndarray, r: np.ndarray, correlated: float = CORRELATED_SAMPLES,
                blocks: tuple[np.ndarray, np.ndarray] | None = None) -> dict | None:
    """Robust least squares of r = J·x, x = (pitch rad, roll rad; configured − true), weak
    priors; x, its 1σ (``correlated`` consecutive samples counted as one; with ``blocks``,
    :meth:`OverlapSamples.pose_blocks`, the poses' height error per block added), the
    samples; None before 3 samples."""
    if len(r) < 3:
        return None
    J = np.asarray(J, dtype=float)[:, :2]
    r = np.asarray(r, dtype=float)
    P = np.diag(1.0 / np.radians([PRIOR_PITCH_DEG, PRIOR_ROLL_DEG]) ** 2)
    x, cov, s2 = huber_fit(J, r, P, HUBER_M, HUBER_M / 3, correlated)
    if blocks is not None and len(blocks[1]) and np.all(blocks[1] > 0):
        Jb, sb = blocks  # one height error per block, common to its samples
        cov = cov + np.linalg.inv((Jb / sb[:, None] ** 2).T @ Jb + P)
    return {"x": x, "sd": np.sqrt(np.diag(cov)), "n": int(r.size), "rms_m": math.sqrt(s2)}


__all__ = ["OverlapSamples", "fit_overlap", "off_the_walls"]
