"""Silage volume above the floor inside the walls (DESIGN §6, volume).

Over the footprint F = cells whose centre lies inside the walls (``SiloGrid.inside_mask``)
and observed O ⊆ F (finite height):

    V   = A Σ_{c ∈ O} c(h_c − f_c)               A = cell area, f = floor height at the centre
    c(x) = x for x > −3 √P_c, else 0             (see ``_clamped``: max(x, 0) of a noisy bare
                                                 floor reads 0.4 σ per cell as volume)

Floor f (:class:`FloorModel`): the surface measured by an ``empty-silo-survey`` session
stored with the silo (cells the survey did not see take the least-squares plane through the
cells it did see), or, without a survey, the configured plane ``silo.floor_slope_pct``.

Uncertainty, two parts added in quadrature:

    σ_ind² = A² Σ_{c ∈ O, h_c > f_c} P_c           cell errors independent (range noise)
    σ_com  = A · |O⁺| · σ_c                          one height error σ_c shared by all cells

The independent sum alone understates the error badly: it shrinks as 1/sqrt(cells), but a
GNSS height offset or an attitude bias moves every cell of a pass together. ``common_std_m``
(σ_c) is the RMS vertical pose uncertainty of the scans that built the map (the mapper
tracks it), treated as fully correlated over the silo — a conservative bound. Cells clamped
at the floor contribute no variance (the clamp's derivative is zero there).

Gaps: at 5 cm cells the beams of one scan (0.25° apart, 2–4 cm at 5–10 m) and successive
scans (3–6 cm apart at packing speed) leave isolated cells unhit, in moiré stripes. A gap
cell inside the footprint whose neighbours were observed is interpolated as the mean of its
observed 3×3 neighbours inside the footprint (a wall top is never a neighbour), repeated ``gap_fill_cells`` times (so gaps up to about twice that
many cells wide close); its variance is its neighbours' mean plus ``GAP_EXTRA_STD_M``². The
interpolated area and the volume standing on it are reported separately
(``interpolated_area_m2``, ``interpolated_volume_m3``); larger unseen areas stay unobserved,
are reported as area and are never filled.

Volume between two surfaces (a session's or a layer's share): :func:`volume_between` with the
lower surface (e.g. the surface at the start of the session, or the compacted surface of the
layer below) in place of the floor, clamped at the floor.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .. import geo
from ..messages import VolumeEstimate


@functools.lru_cache(maxsize=8)
def _footprint(grid: geo.SiloGrid) -> tuple[np.ndarray, np.ndarray]:
    """(inside mask, plane floor height at every cell centre) — fixed per grid."""
    u, _ = grid.cell_centres()
    inside = grid.inside_mask()
    floor = grid.floor_z(u)
    inside.flags.writeable = False
    floor.flags.writeable = False
    return inside, floor


class FloorModel:
    """Floor height per cell: the configured plane, or a stored empty-silo survey."""

    def __init__(self, grid: geo.SiloGrid, z: np.ndarray | None = None, source: str = "plane"):
        self.grid = grid
        if z is None:
            z = _footprint(grid)[1]
            source = "plane"
        z = np.array(z, dtype=np.float64)
        z.flags.writeable = False
        self.z = z
        self.source = source

    @classmethod
    def plane(cls, grid: geo.SiloGrid) -> "FloorModel":
        return cls(grid)

    @classmethod
    def from_survey(cls, grid: geo.SiloGrid, height: np.ndarray, min_cells: int = 100) -> "FloorModel":
        """Floor from the height layer of an empty-silo survey on the same grid. Cells the
        survey saw inside the walls keep their height; the others take the plane
        z = a + b u + c v fitted to them by least squares. Too few observed cells: the plane
        of the config."""
        h = np.asarray(height, dtype=np.float64)
        if h.shape != (grid.nu, grid.nv):
            raise ValueError(f"survey grid {h.shape} does not match the silo grid {(grid.nu, grid.nv)}")
        inside, plane = _footprint(grid)
        seen = inside & np.isfinite(h)
        if np.count_nonzero(seen) < min_cells:
            return cls(grid)
        U, V = grid.cell_centres()
        A = np.column_stack([np.ones(np.count_nonzero(seen)), U[seen], V[seen]])
        coef, *_ = np.linalg.lstsq(A, h[seen], rcond=None)
        fit = coef[0] + coef[1] * U + coef[2] * V
        z = np.where(seen, h, fit)
        return cls(grid, z, "survey")


GAP_EXTRA_STD_M = 0.02  # extra 1-sigma of an interpolated cell (surface roughness at 5-15 cm)


def fill_gaps(height: np.ndarray, variance: np.ndarray, inside: np.ndarray, iterations: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(height, variance, interpolated mask) with small gaps inside the footprint filled from
    their observed 3x3 neighbours inside the walls, ``iterations`` times. Vectorised; the sums
    are taken only at the candidate cells (a gap with >= 2 observed neighbours), found with a
    uint8 neighbour count, so a snapshot of a large, mostly unseen grid stays cheap."""
    height = np.asarray(height, dtype=np.float64)
    variance = np.asarray(variance, dtype=np.float64)
    it = max(0, int(iterations))
    known0 = np.isfinite(height) & inside
    rows, cols = np.flatnonzero(known0.any(axis=1)), np.flatnonzero(known0.any(axis=0))
    if rows.size == 0 or it == 0:
        return height.copy(), variance.copy(), np.zeros(height.shape, dtype=bool)
    # a gap more than ``iterations`` cells from every observed cell cannot be reached: work on
    # the bounding box of the observed cells grown by that much
    r0, r1 = max(rows[0] - it, 0), min(rows[-1] + it + 1, height.shape[0])
    c0, c1 = max(cols[0] - it, 0), min(cols[-1] + it + 1, height.shape[1])
    box = (slice(r0, r1), slice(c0, c1))
    hb, pb, fb = _fill_box(height[box], variance[box], inside[box], it)
    h_out, p_out = height.copy(), variance.copy()
    filled = np.zeros(height.shape, dtype=bool)
    h_out[box], filled[box] = hb, fb
    p_out[box][fb] = pb[fb]
    return h_out, p_out, filled


def _fill_box(height: np.ndarray, variance: np.ndarray, inside: np.ndarray, iterations: int):
    nu, nv = height.shape
    W = nv + 2
    # padded flat copies: the border ring is never known, so neighbour offsets need no bounds test
    hp = np.full((nu + 2, W), np.nan)
    hp[1:-1, 1:-1] = height
    pp = np.zeros((nu + 2, W))
    pp[1:-1, 1:-1] = np.where(np.isfinite(variance), variance, 0.0)
    ins = np.zeros((nu + 2, W), dtype=bool)
    ins[1:-1, 1:-1] = inside
    known = np.isfinite(hp) & ins
    hf, pf, kf = hp.reshape(-1), pp.reshape(-1), known.reshape(-1)
    filled = np.zeros(hp.shape, dtype=bool)
    offs = np.array([-W - 1, -W, -W + 1, -1, 1, W - 1, W, W + 1])
    for _ in range(max(0, int(iterations))):
        k8 = known.view(np.uint8)
        n = (k8[:-2, :-2] + k8[:-2, 1:-1] + k8[:-2, 2:] + k8[1:-1, :-2] + k8[1:-1, 2:]
             + k8[2:, :-2] + k8[2:, 1:-1] + k8[2:, 2:])
        # >= 2 observed neighbours (note: beyond a straight edge a cell has three, so the edge of
        # the observed area grows by up to ``iterations`` cells: reported as interpolated area)
        take = ins[1:-1, 1:-1] & ~known[1:-1, 1:-1] & (n >= 2)
        iu, iv = np.nonzero(take)
        if iu.size == 0:
            break
        c = (iu + 1) * W + (iv + 1)
        j = c[None, :] + offs[:, None]
        kj = kf[j]
        cnt = kj.sum(axis=0)
        sh = np.where(kj, hf[j], 0.0).sum(axis=0)
        sp = np.where(kj, pf[j], 0.0).sum(axis=0)
        hf[c] = sh / cnt
        pf[c] = sp / cnt + GAP_EXTRA_STD_M**2
        kf[c] = True
        filled.reshape(-1)[c] = True
    return hp[1:-1, 1:-1], pp[1:-1, 1:-1], filled[1:-1, 1:-1]


#: cells within this many sigma of the lower surface count un-clamped (see ``_clamped``)
FLOOR_NOISE_K = 3.0


def _clamped(dh: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Height above the lower surface, clamped at 0 only where the cell is clearly below it.

    max(h − f, 0) of a noisy height over a bare floor has mean σ/√(2π) > 0 (0.4 σ: 0.6 cm per
    cell at σ = 1.5 cm, over a whole empty silo several m³). Within ``FLOOR_NOISE_K`` σ of the
    floor the signed difference is summed instead (noise cancels: unbiased on a bare floor);
    only cells more than that below the floor are clamped (a real dip, or a floor model error)."""
    with np.errstate(invalid="ignore"):
        near = dh >= -FLOOR_NOISE_K * np.sqrt(np.where(np.isfinite(P), P, 0.0))
    return np.where(dh > 0, dh, np.where(near, dh, 0.0))


def _estimate(dh: np.ndarray, P: np.ndarray, observed: np.ndarray, n_in: int, a: float,
              common_std_m: float, interpolated: np.ndarray | None = None) -> VolumeEstimate:
    dc = _clamped(dh, P)
    above = dc != 0
    vol = a * float(np.sum(dc))
    n_interp = int(np.count_nonzero(interpolated)) if interpolated is not None else 0
    v_interp = a * float(np.sum(dc[interpolated])) if n_interp else 0.0
    pv = P[above]
    pv = pv[np.isfinite(pv)]
    s_ind = a * math.sqrt(float(np.sum(pv))) if pv.size else 0.0
    s_com = a * int(np.count_nonzero(above)) * float(common_std_m)
    n_obs = int(np.count_nonzero(observed)) - n_interp
    return VolumeEstimate(
        volume_m3=vol,
        std_m3=math.hypot(s_ind, s_com),
        observed_area_m2=n_obs * a,
        unobserved_area_m2=(n_in - n_obs - n_interp) * a,
        footprint_area_m2=n_in * a,
        std_independent_m3=s_ind,
        std_common_m3=s_com,
        interpolated_area_m2=n_interp * a,
        interpolated_volume_m3=v_interp,
    )


def compute_volume(height: np.ndarray, variance: np.ndarray, grid: geo.SiloGrid, *,
                   floor: FloorModel | np.ndarray | None = None, common_std_m: float = 0.0,
                   gap_fill_cells: int = 0) -> VolumeEstimate:
    h = np.asarray(height, dtype=np.float64)
    P = np.asarray(variance, dtype=np.float64)
    inside, plane = _footprint(grid)
    f = plane if floor is None else (floor.z if isinstance(floor, FloorModel) else np.asarray(floor, dtype=np.float64))
    interpolated = None
    if gap_fill_cells > 0:
        h, P, filled = fill_gaps(h, P, inside, gap_fill_cells)
    observed = inside & np.isfinite(h)
    if gap_fill_cells > 0:
        interpolated = filled[observed]
    return _estimate(h[observed] - f[observed], P[observed], observed, int(np.count_nonzero(inside)),
                     grid.cell_area_m2, common_std_m, interpolated)


def volume_between(top: np.ndarray, top_variance: np.ndarray, bottom: np.ndarray, grid: geo.SiloGrid, *,
                   floor: FloorModel | np.ndarray | None = None, common_std_m: float = 0.0) -> VolumeEstimate:
    """Volume of ``top`` above ``bottom`` (clamped at the floor) over cells where both are known
    (a cell with no ``bottom`` counts from the floor). The variance is that of ``top`` only:
    the lower surface is taken as given (it is a stored, older estimate). A common height
    error moves both surfaces alike and cancels, so ``common_std_m`` is 0 by default here."""
    h = np.asarray(top, dtype=np.float64)
    inside, plane = _footprint(grid)
    f = plane if floor is None else (floor.z if isinstance(floor, FloorModel) else np.asarray(floor, dtype=np.float64))
    b = np.asarray(bottom, dtype=np.float64)
    base = np.where(np.isfinite(b), np.maximum(b, f), f)
    observed = inside & np.isfinite(h)
    return _estimate(h[observed] - base[observed], np.asarray(top_variance, dtype=np.float64)[observed], observed,
                     int(np.count_nonzero(inside)), grid.cell_area_m2, common_std_m)


__all__ = ["FloorModel", "compute_volume", "fill_gaps", "volume_between"]
