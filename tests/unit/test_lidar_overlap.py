"""The lidar against itself (pipeline/lidar_overlap.py), on exact synthetic readings: two lanes'
readings of one plane with a known roll and pitch error, cells driven over or changed between
the readings left out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symeterd.pipeline.lidar_overlap import CELL_M, OverlapSamples, fit_overlap


def scan_line(u_m: float, v_lane_m: float, x_err: tuple[float, float], ahead_m: float = 5.4, z0=None):
    """One scan line across level ground 5.4 m ahead of a tractor on lane ``v_lane_m`` (facing
    +E): the returns at cell centres, read J·x too high (J: pitch −ahead, roll the cross offset)."""
    v = np.arange(-4.0, 4.0, CELL_M) + 0.5 * CELL_M
    E = np.full(v.size, u_m + ahead_m)
    N = v
    y = v - v_lane_m
    J = np.column_stack([np.full(v.size, -ahead_m), y])
    z = (np.zeros(v.size) if z0 is None else z0(E, N)) + J @ np.asarray(x_err)
    p = np.repeat(np.column_stack([E, N, z]), 3, axis=0)  # three returns a cell
    return p, np.repeat(J, 3, axis=0), np.repeat(y, 3)


def drive_two_lanes(x_err, driven=None, z_later=None) -> OverlapSamples:
    o = OverlapSamples()
    t = 0
    for lane, z0 in ((0.0, None), (1.5, z_later)):
        for k in range(40):
            t += 100_000_000
            u = 0.2 * k
            if driven is not None and lane:
                o.on_contacts(t, driven)
            o.add_scan(t, *scan_line(u, lane, x_err, z0=z0))
        t += 20_000_000_000
    return o


def test_a_roll_error_between_two_lanes_is_fitted():
    x = (0.0, math.radians(1.0))  # configured − true: 1° of roll
    o = drive_two_lanes(x)
    J, r = o.samples()
    assert len(r) >= 20
    f = fit_overlap(J, r)
    assert math.degrees(f["x"][1]) == pytest.approx(1.0, abs=0.05)


def test_no_error_no_difference():
    f = fit_overlap(*drive_two_lanes((0.0, 0.0)).samples())
    assert abs(math.degrees(f["x"][1])) < 0.05 and abs(math.degrees(f["x"][0])) < 0.2


def test_cells_driven_over_or_changed_between_the_readings_make_no_sample():
    o = drive_two_lanes((0.0, math.radians(1.0)), z_later=lambda E, N: np.where(N > 0, 0.2, 0.0))
    n_changed = len(o.samples()[1])
    n_all = len(drive_two_lanes((0.0, math.radians(1.0))).samples()[1])
    assert 0 < n_changed < 0.75 * n_all  # half the width was loaded 0.2 m between the lanes
    f = fit_overlap(*o.samples())
    assert math.degrees(f["x"][1]) == pytest.approx(1.0, abs=0.05)  # what is left is unbiased


def test_cells_the_tyres_stood_on_between_the_readings_make_no_sample():
    """The tyres sink the forage: a cell driven over since its last reading is no reference."""
    x = (0.0, math.radians(1.0))
    tyres = np.array([[E, N] for E in np.arange(5.0, 14.0, 0.2) for N in (-2.0, -1.0, 0.0, 1.0, 2.0, 3.0)])
    o = drive_two_lanes(x, driven=tyres)
    n_all = len(drive_two_lanes(x).samples()[1])
    assert len(o.samples()[1]) < 0.5 * n_all
