"""Silage volume above the floor inside the walls (DESIGN §6, volume).

Over the footprint F = cells whose centre lies inside the walls (``SiloGrid.inside_mask``)
and observed O ⊆ F (finite height):

    V   = A Σ_{c ∈ O} max(h_c − f_c, 0)          A = cell area, f = floor height at the centre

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
observed 3×3 neighbours, repeated ``gap_fill_cells`` times (so gaps up to about twice that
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
    their observed 3x3 neighbours, ``iterations`` times (vectorised box sums, no cell loop)."""
    h = np.array(height, dtype=np.float64)
    P = np.array(variance, dtype=np.float64)
    filled = np.zeros(h.shape, dtype=bool)
    for _ in range(max(0, int(iterations))):
        known = np.isfinite(h)
        gap = inside & ~known
        if not gap.any():
            break
        hk = np.where(known, h, 0.0)
        pk = np.where(known & np.isfinite(P), P, 0.0)
        n = _box3(known.astype(np.float64))
        take = gap & (n >= 2)  # at least two observed neighbours: no extrapolation off an edge
        if not take.any():
            break
        s_h = _box3(hk)
        s_p = _box3(pk)
        h[take] = s_h[take] / n[take]
        P[take] = s_p[take] / n[take] + GAP_EXTRA_STD_M**2
        filled |= take
    return h, P, filled


def _box3(a: np.ndarray) -> np.ndarray:
    """Sum over each cell's 3x3 neighbourhood (zero padding)."""
    p = np.pad(a, 1)
    return (p[:-2, :-2] + p[:-2, 1:-1] + p[:-2, 2:] + p[1:-1, :-2] + p[1:-1, 1:-1] + p[1:-1, 2:]
            + p[2:, :-2] + p[2:, 1:-1] + p[2:, 2:])


def _estimate(dh: np.ndarray, P: np.ndarray, observed: np.ndarray, n_in: int, a: float,
              common_std_m: float, interpolated: np.ndarray | None = None) -> VolumeEstimate:
    above = dh > 0
    vol = a * float(np.sum(dh[above]))
    n_interp = int(np.count_nonzero(interpolated)) if interpolated is not None else 0
    v_interp = a * float(np.sum(np.maximum(dh[interpolated], 0.0))) if n_interp else 0.0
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
