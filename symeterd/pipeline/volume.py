"""Silage volume above the floor inside the walls (DESIGN §6, volume).

Over the footprint F = cells whose centre lies inside the walls (``SiloGrid.inside_mask``)
and observed O ⊆ F (finite height):

    V   = A Σ_{c ∈ O} max(h_c − f(u_c), 0)          A = cell area, f = floor height at the centre
    σ_V² = A² Σ_{c ∈ O, h_c > f(u_c)} P_c

The variance assumes independent cells. It is a lower bound: errors shared by many cells (a
GNSS height offset, an attitude bias during a pass) are correlated, and a common height error
δ over the observed area moves V by A·|O|·δ — far more than the independent sum suggests.
Cells clamped at the floor contribute no variance (the clamp's derivative is zero there).
Unobserved cells are reported as area, never filled or interpolated.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .. import geo
from ..messages import VolumeEstimate


@functools.lru_cache(maxsize=8)
def _footprint(grid: geo.SiloGrid) -> tuple[np.ndarray, np.ndarray]:
    """(inside mask, floor height at every cell centre) — fixed per grid, so computed once."""
    u, _ = grid.cell_centres()
    inside = grid.inside_mask()
    floor = grid.floor_z(u)
    inside.flags.writeable = False
    floor.flags.writeable = False
    return inside, floor


def compute_volume(height: np.ndarray, variance: np.ndarray, grid: geo.SiloGrid) -> VolumeEstimate:
    h = np.asarray(height, dtype=np.float64)
    P = np.asarray(variance, dtype=np.float64)
    inside, floor = _footprint(grid)
    observed = inside & np.isfinite(h)
    a = grid.cell_area_m2
    dh = h[observed] - floor[observed]
    above = dh > 0
    vol = a * float(np.sum(dh[above]))
    pv = P[observed][above]
    pv = pv[np.isfinite(pv)]
    std = a * math.sqrt(float(np.sum(pv))) if pv.size else 0.0
    n_in = int(np.count_nonzero(inside))
    n_obs = int(np.count_nonzero(observed))
    return VolumeEstimate(
        volume_m3=vol,
        std_m3=std,
        observed_area_m2=n_obs * a,
        unobserved_area_m2=(n_in - n_obs) * a,
        footprint_area_m2=n_in * a,
    )


__all__ = ["compute_volume"]
