"""The lidar's yaw from the side walls (pipeline/lidar_walls.py), on exact synthetic returns of
the shipped silo's wall faces: a yaw error is recovered, a sideways offset of every return
(the lidar's y, the antenna's lever arm) is not read as yaw."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import Config
from symeterd.pipeline.lidar_walls import WallSamples, fit_walls


def _wall_scans(yaw_err_rad: float, offset_m: float = 0.0, v_lane_m: float = -3.0):
    cfg = Config()
    g = geo.SiloGrid.from_config(cfg.silo)
    t_L = cfg.mounts.lidar.position_m()
    u3 = np.array([*g.u_axis, 0.0])
    R = np.column_stack([u3, np.cross([0.0, 0.0, 1.0], u3), [0.0, 0.0, 1.0]])  # facing into the silo
    c, s = math.cos(yaw_err_rad), math.sin(yaw_err_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    walls = WallSamples(g)
    for u_c in np.arange(4.0, 20.0, 0.5):
        pos = np.array([*g.silo_to_site(np.array([u_c, v_lane_m])), float(g.floor_z(u_c)) + 1.5])
        pts = []
        for side in (-1.0, 1.0):  # returns on both faces, from the top (nearer) to the foot (further)
            for k, h in enumerate(np.linspace(0.6, 1.4, 12)):
                u = u_c + 2.8 + 2.6 * k / 11
                en = g.silo_to_site(np.array([u, side * g.width_m / 2]))
                pts.append([en[0], en[1], float(g.floor_z(u)) + 1.5 + h])
        p_V_true = (np.array(pts) - pos) @ R  # R.T applied to each
        p_V = t_L + (p_V_true - t_L) @ Rz.T + np.array([0.0, offset_m, 0.0])  # as configured
        p_S = pos + p_V @ R.T
        walls.add_scan(p_S, p_V, np.repeat(R[None], len(p_V), axis=0), t_L)
    return walls


@pytest.mark.parametrize("yaw_deg", [1.0, -2.0])
def test_a_yaw_error_turns_the_walls_and_is_recovered(yaw_deg):
    w = _wall_scans(math.radians(yaw_deg))
    f = fit_walls(*w.samples())
    assert f["n"] >= 60
    assert math.degrees(f["x"][0]) == pytest.approx(yaw_deg, abs=0.05)


def test_a_sideways_offset_is_not_read_as_yaw():
    f = fit_walls(*_wall_scans(0.0, offset_m=0.3).samples())
    assert abs(math.degrees(f["x"][0])) < 0.05
    assert abs(f["x"][1]) == pytest.approx(0.3, abs=0.02)


def test_the_filters_heading_sigma_stays_in_the_yaws():
    w = _wall_scans(0.0)
    f = fit_walls(*w.samples(), pose_yaw_std_rad=math.radians(0.3))
    assert math.degrees(f["sd"][0]) >= 0.3
