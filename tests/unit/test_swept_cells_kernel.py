"""The pass counter's swept cells: the C kernel's per-tyre test (_fusec.swept_cells) gives the
cells of its numpy definition (passes._swept_cells_numpy), bit for bit, over random steps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import SiloConfig, TractorConfig
from symeterd.pipeline import passes
from symeterd.pipeline.compaction import PassCounter

SILO = SiloConfig(length_m=30.0, width_m=10.0, cell_m=0.1, margin_m=3.0, axis_azimuth_deg=73.0)
GRID = geo.SiloGrid.from_config(SILO)


class _Reference:
    """The numpy definition in the kernel's place (same arguments, same result type)."""

    def __init__(self, grid):
        self.grid = grid

    def swept_cells(self, uv, ca, sa, half, rad, tyres, grid, line, sign, ha_line):
        return passes._swept_cells_numpy(self.grid, uv, ca, sa, half, tyres, line, sign, ha_line).tobytes()


def _steps(rng, n):
    """Steps anywhere over the grid and past its edges: straight, turning, reversing, on the spot."""
    lo, hi = GRID.silo_to_site(np.array([-4.0, -4.0])), GRID.silo_to_site(np.array([34.0, 14.0]))
    for _ in range(n):
        xy0 = rng.uniform(np.minimum(lo, hi), np.maximum(lo, hi))
        h0 = rng.uniform(-math.pi, math.pi)
        step = rng.choice([0.0, 0.01, 0.05, 0.2, 0.7, 2.5]) * rng.choice([1.0, -1.0])
        turn = rng.choice([0.0, 0.01, 0.2, -0.5])
        xy1 = xy0 + step * np.array([math.cos(h0), math.sin(h0)])
        yield xy0, h0, xy1, turn, abs(step) + 0.95 * abs(turn)


@pytest.mark.parametrize("contacts", [False, True])
def test_the_kernel_gives_the_numpy_definitions_cells(monkeypatch, contacts):
    pc = PassCounter(GRID, TractorConfig())
    rng = np.random.default_rng(20 + contacts)
    calls = []
    for xy0, h0, xy1, turn, travel in _steps(rng, 300):
        if contacts:  # the tyres' contact lines (no length): the half-open pieces along the motion
            args = [(pc._REAR, pc._contact_half[2:]), (pc._FRONT, pc._contact_half[:2])]
        else:
            args = [((0, 1, 2, 3), None)]
        for tyres, half in args:
            calls.append((xy0, h0, xy1, turn, travel, tyres, half))
    got = [pc._swept_cells(*c) for c in calls]
    monkeypatch.setattr(passes, "_fusec", _Reference(GRID))
    want = [pc._swept_cells(*c) for c in calls]
    assert sum(w.size for w in want) > 1000  # the steps do cover cells
    assert sum(w.size == 0 for w in want) > 0  # and some fall off the grid
    for g, w in zip(got, want):
        assert g.dtype == np.int64 and np.array_equal(g, w)


def test_the_kernel_refuses_arrays_it_cannot_read():
    with pytest.raises(TypeError):
        passes._fusec.swept_cells(np.zeros((2, 4, 2), dtype=np.float32), np.zeros(2), np.zeros(2), np.zeros((4, 2)),
                                  np.zeros(4), (0, 1, 2, 3), (0.0, 0.0, 0.1, 10, 10), False, 1.0, 0.0)
    with pytest.raises(ValueError):
        passes._fusec.swept_cells(np.zeros((2, 4, 2)), np.zeros(2), np.zeros(2), np.zeros((1, 2)), np.zeros(1), (4,),
                                  (0.0, 0.0, 0.1, 10, 10), False, 1.0, 0.0)
