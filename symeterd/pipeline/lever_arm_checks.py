"""The lever-arm test's checks on the shadow filter (DESIGN §5; docs/localization.md,
"Self-tests"): the configured antenna position's plausibility, the shadow filter's estimate
against it, and a tilt of the main filter that is the lever arm's. A part of
:class:`~.selftest.SelfTests`, which holds the state and the results these steps read and set.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from ..messages import GnssFix
from .imu_mount_checks import TILT_TOL_DEG

LEVER_TOL_M = 0.10  # horizontal difference to the shadow estimate that fails the test ...
LEVER_DECIDE_STD_M = 0.04  # ... once its 1-sigma (x and y) is below this
LEVER_GIVE_UP_S = 900.0  # no verdict after this much driving: the shadow filter is dropped
#: an axis of the lever arm still unobserved after this much driving: the installer is told
#: the present driving cannot verify it (a few minutes of the packing pattern, issue 17)
LEVER_UNVERIFIED_S = 150.0
#: a bracket tilt θ moves the shadow's lever arm by ≈ θ × the antenna's height (2–3 m: 0.16 m
#: for 3.5°): a lever-arm difference below this waits for the tilt to be measured on that axis
LEVER_TILT_M = 0.3


class LeverArmFilter(Protocol):
    """The shadow filter of the lever-arm test (``eskf.lever_arm_filter``)."""

    @property
    def initialised(self) -> bool: ...

    def update(self, msg) -> list: ...

    def lever_arm_estimate(self) -> tuple[np.ndarray, np.ndarray]: ...


class LeverArmChecks:
    """The lever-arm steps of :class:`~.selftest.SelfTests` (a base of it: they read and set its
    results, ``mounts``, the shadow filter and the tilt checks)."""

    def _lever_from_tilt(self, f: GnssFix, pitch: float, roll: float | None, out: list) -> None:
        """The main filter's tilt is the lever arm's: the lever-arm test fails with the shadow's estimate."""
        lev, sd = self._shadow.lever_arm_estimate()
        sd = np.asarray(sd[:2], dtype=float)
        g = self.mounts.gnss
        d = lev[:2] - np.array([g.x_m, g.y_m])
        sp = self._tilt_shadow.pitch_error_deg()
        tilt = f"pitched {pitch:+.1f}°" + ("" if roll is None else f", rolled {roll:+.1f}°")
        fix = (f"set [mounts.gnss] x_m = {lev[0]:.2f}, y_m = {lev[1]:.2f} (estimated ± {np.max(sd):.2f} m while driving), "
               "or run `symeterd calibrate` on a recorded drive for the centimetres")
        self._set("lever_arm", False, f.t_ns, f"The antenna lever arm is {float(np.hypot(*d)):.2f} m off the filter's estimate: "
                  f"with [mounts.gnss] as configured the filter is {tilt} against the tractor's motion, with the estimated "
                  f"lever arm {sp[0]:+.1f}°: the antenna lever arm is wrong, not the IMU bracket.", fix, out,
                  difference_m=round(float(np.hypot(*d)), 3), estimate_m=[round(float(x), 3) for x in lev],
                  estimate_std_m=[round(float(x), 3) for x in sd], filter_pitch_error_deg=round(pitch, 2),
                  lever_estimated=True)
        self._res["imu_tilt"]["message"] = ("Waiting: the lever_arm check fails (a wrong lever arm tilts the filter); "
                                            "the tilt is measured once that is fixed.")

    def _lever_config(self, t: int, out: list) -> None:
        self._lever_config_checked = True
        g = self.mounts.gnss
        dist = math.sqrt(g.x_m ** 2 + g.y_m ** 2 + g.z_m ** 2)
        if g.z_m <= 0.3 or dist > 8.0:
            self._set("lever_arm", False, t, f"The antenna lever arm ({g.x_m:g}, {g.y_m:g}, {g.z_m:g}) m is implausible "
                      "(below the cab or far from the rear axle).",
                      "measure the antenna from the rear-axle centre on the ground and set [mounts.gnss] x_m, y_m, z_m", out)

    def _shadow_lever(self, f: GnssFix, out: list) -> None:
        sh = self._shadow
        if sh is None or not sh.initialised:
            return
        lev, sd = sh.lever_arm_estimate()
        sd = np.asarray(sd[:2], dtype=float)  # horizontal: the height is hardly observable
        if self._moving_s < 20.0:
            return
        if self._moving_s > LEVER_GIVE_UP_S:
            self._shadow = None
            return
        g = self.mounts.gnss
        cfg = np.array([g.x_m, g.y_m])
        d = lev[:2] - cfg
        seen = sd <= LEVER_DECIDE_STD_M
        tol = np.maximum(LEVER_TOL_M, 4.0 * sd)
        wrong = seen & (np.abs(d) > tol)
        nis = self._mean_nis()
        data = {"estimate_m": [round(float(x), 3) for x in lev], "estimate_std_m": [round(float(x), 3) for x in sd],
                "mean_nis": nis}
        if wrong.any() and not self._tilt_measured_for(wrong, d):
            self._res["lever_arm"]["message"] = ("Waiting for the IMU tilt check: a tilted bracket also moves the estimated "
                                                 "lever arm (by its tilt × the antenna's height).")
            return
        if wrong.any():
            dist = float(np.linalg.norm(d[seen]))
            new = np.where(seen, lev[:2], cfg)
            unseen = [n for n, ok in zip(("x_m", "y_m"), seen) if not ok]
            fix = (f"set [mounts.gnss] x_m = {new[0]:.2f}, y_m = {new[1]:.2f} (estimated ± {np.max(sd[seen]):.2f} m"
                   + (f"; {', '.join(unseen)} not verified without a turn" if unseen else "") + "), or run "
                   "`symeterd calibrate` on a recorded drive")
            self._set("lever_arm", False, f.t_ns, f"The antenna lever arm is {dist:.2f} m off the filter's estimate while "
                      "driving: [mounts.gnss] is wrong (or the IMU mount).", fix, out, difference_m=round(dist, 3), **data,
                      lever_estimated=True)
        elif seen.all():
            if not self._filter_healthy():
                return  # never OK while the main filter rejects fixes (its own verdict in _innovations)
            dist = float(np.hypot(*d))
            self._set("lever_arm", True, f.t_ns, f"The antenna lever arm agrees with the filter's estimate within {dist * 100:.0f} cm "
                      f"(± {np.hypot(*sd) * 100:.0f} cm): lever arm plausible.", "", out, difference_m=round(dist, 3), **data)
        elif self._moving_s > LEVER_UNVERIFIED_S:
            ok = [n for n, s_ in zip(("x_m (forward)", "y_m (sideways)"), seen) if s_]
            bad = [n for n, s_ in zip(("x_m (forward)", "y_m (sideways)"), seen) if not s_]
            self._warn("lever_arm", f.t_ns, ("The antenna's " + " and ".join(ok) + " agrees with [mounts.gnss]. ") if ok else "",
                       f"The antenna's {' and '.join(bad)} cannot be verified without a turn: drive a turn (an S-bend "
                       "or a circle on the apron) to check it.", out)

    def _lever_refine(self, f: GnssFix, out: list) -> None:
        """The lever-arm test failed on the main filter's innovations ("rejects 26 % of the fixes":
        the IMU mount or the lever arm): once the shadow filter puts the antenna well away from
        [mounts.gnss] (beyond ``LEVER_TILT_M``, which no bracket tilt makes, and 4σ) the failure
        names the lever arm and its estimate."""
        sh = self._shadow
        if sh is None or not sh.initialised or self._moving_s < 20.0:
            return
        lev, sd = sh.lever_arm_estimate()
        sd = np.asarray(sd[:2], dtype=float)
        g = self.mounts.gnss
        d = lev[:2] - np.array([g.x_m, g.y_m])
        if not np.any((np.abs(d) > np.maximum(LEVER_TILT_M, 4.0 * sd)) & (sd <= 2.5 * LEVER_DECIDE_STD_M)):
            return
        dist = float(np.hypot(*d))
        self._set("lever_arm", False, f.t_ns, f"The main filter rejects GNSS fixes and the antenna lever arm is {dist:.2f} m "
                  "off the filter's estimate while driving: [mounts.gnss] is wrong.",
                  f"set [mounts.gnss] x_m = {lev[0]:.2f}, y_m = {lev[1]:.2f} (estimated ± {np.max(sd):.2f} m), or run "
                  "`symeterd calibrate` on a recorded drive for the centimetres", out, difference_m=round(dist, 3),
                  estimate_m=[round(float(x), 3) for x in lev], estimate_std_m=[round(float(x), 3) for x in sd],
                  lever_estimated=True)

    def _tilt_measured_for(self, wrong: np.ndarray, d: np.ndarray) -> bool:
        """Whether a lever-arm difference may fail now: beyond ``LEVER_TILT_M`` at once; below it only
        once the tilt about that axis is measured within tolerance (x: the pitch, y: the roll)."""
        if np.all(np.abs(d[wrong]) >= LEVER_TILT_M):
            return True
        if self._res["imu_tilt"]["state"] == "pass":
            return True
        if self._res["imu_tilt"]["state"] == "fail":
            return False
        # the pitch is measured within 20 s of driving (wait for it); the roll needs a turn, as the
        # sideways lever arm does: only a roll measured beyond tolerance holds the y axis back
        p = self._tilt.pitch_error_deg()
        r = self._tilt.roll_error_deg()
        ok_x = p is not None and abs(p[0]) <= TILT_TOL_DEG
        ok_y = r is None or abs(r[0]) <= TILT_TOL_DEG
        return all(ok for ok, w, di in zip((ok_x, ok_y), wrong, d) if w and abs(di) < LEVER_TILT_M)

    def _mean_nis(self) -> float | None:
        nis = self._nis_last
        return None if nis is None else round(nis, 2)
