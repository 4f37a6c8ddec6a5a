"""Standstill: the one rule that tells the tractor standing from the tractor moving, shared by
the filter's levelling and zero-velocity updates (:mod:`.eskf_aiding`) and the gravity
self-test (:mod:`.selftest`); docs/localization.md, "Standstill".

Engine vibration reaches the IMU through its mount: the cab rocks on its mounts, and a
rotation θ about a point near the ground moves an IMU at height h by h θ, so the spread of the
accelerometer samples at idle grows with the mount's height (the tractor-seat measurements of
Servadio et al., Sensors 2014, 14(10), 19713: lateral vibration rises linearly with the seat's
height above the ground). A fixed spread threshold either misses rest on a cab roof or takes
slow driving for rest low on the chassis. What does distinguish rest at any mount:

* the GNSS speed (Doppler) when a fix is recent: above ``moving_speed_mps`` it is motion,
  whatever the accelerometer says (three times the 0.05 m/s velocity accuracy u-blox gives
  for the ZED-F9P, data sheet UBX-17051259: a standing receiver's speed noise is no motion);
* the mean angular rate over the window (the bias removed where the owner knows it): the
  vibration's rotation averages out, turning does not;
* the spread of the accelerometer samples against the **vibration floor** learnt while the
  GNSS says the tractor stands: rest is a spread below ``max(acc_std_mps2, VIBRATION_MARGIN ×
  floor)``; without a learnt floor the fixed ``acc_std_mps2`` alone;
* the window mean steady: once a standstill has begun, the mean of the window may not leave
  the standstill's mean by more than ``mean_tolerance_mps2(MEAN_STEADY_MPS2)`` (moving off
  accelerates the mean away; the vibration moves the 0.25 s mean by a fraction of the floor,
  ``MEAN_VIBRATION_FRACTION``). The ZUPT's own check of the window's kinematic acceleration
  uses the same tolerance.

The window is the last ``WINDOW_SAMPLES`` samples (0.25 s at the MTi's 100 Hz), kept as
running sums in plain floats (this runs at the IMU rate). ``why()`` says in words what keeps
the verdict at "moving" (the self-test's waiting message).
"""

from __future__ import annotations

import math
from collections import deque

#: the window of the statistics (0.25 s at 100 Hz) and the fewest samples that give a verdict
WINDOW_SAMPLES = 25
MIN_SAMPLES = 10
#: rest: a spread up to this multiple of the learnt vibration floor (an engine's idle varies by
#: a few tens of per cent; driving over a packed heap shakes the cab several times harder)
VIBRATION_MARGIN = 2.0
#: the floor follows the spread at rest with this time constant (s): an engine speed change
#: re-learns it within seconds, a single knock does not
FLOOR_TAU_S = 5.0
#: the window mean may leave the standstill's mean by this much (m/s²) at least; moving off at
#: the tractor's 0.5 m/s² leaves it within a fraction of a second
MEAN_STEADY_MPS2 = 0.3
#: the GNSS speed above which the tractor moves (m/s; see above)
GNSS_MOVING_MPS = 0.15
#: the 0.25 s window mean keeps at most this fraction of the vibration's spread: a sine at
#: 11 Hz or above (the engine-borne frequencies, docs/simulator.md) averages over the window to
#: at most 1/(π·11·0.25) ≈ 0.12 of its amplitude, 0.16 of its standard deviation
MEAN_VIBRATION_FRACTION = 0.25
#: a GNSS speed older than this (s) is not evidence either way
SPEED_MAX_AGE_S = 0.5
#: without a known gyro bias (before levelling, the self-test) the mean rate limit is at least
#: this (°/s): the MTi-28A's calibrated rate carries a turn-on bias of a fraction of a degree per second
UNKNOWN_BIAS_GYRO_DPS = 2.0
#: the running sums are recomputed from the window this often (samples), against rounding drift
RESUM_SAMPLES = 10_000


class StandstillDetector:
    """Feed every IMU sample (``add_imu``; angular rate rad/s and specific force m/s², both in
    the vehicle frame) and every GNSS speed (``add_speed``); ``still`` is the verdict of the
    last sample, ``run_n`` / ``run_mean_f`` / ``run_mean_w`` the standstill so far (reset when
    it ends)."""

    def __init__(self, *, acc_std_mps2: float, gyro_dps: float, moving_speed_mps: float = GNSS_MOVING_MPS,
                 rate_hz: float = 100.0):
        self.acc_std_mps2 = float(acc_std_mps2)
        self.gyro_radps = math.radians(gyro_dps)
        self.moving_speed_mps = float(moving_speed_mps)
        self._floor_alpha = 1.0 - math.exp(-1.0 / (FLOOR_TAU_S * rate_hz))
        self.floor_mps2: float | None = None  # the learnt vibration floor (max-axis spread at rest)
        self._win: deque = deque()
        self._s = [0.0] * 6  # running sums of w (3) and f (3)
        self._ss = [0.0] * 3  # running sums of f²
        self._ssw = [0.0] * 3  # running sums of w²
        self._since_resum = 0
        self._speed: tuple[int, float] | None = None  # (t_ns, GNSS speed)
        self.still = False
        self.run_n = 0
        self._run_f = [0.0, 0.0, 0.0]
        self._run_w = [0.0, 0.0, 0.0]
        self._t_ns = 0
        self._reason = ["no IMU data yet"]

    @classmethod
    def from_config(cls, loc) -> "StandstillDetector":
        """The detector of ``[localization]`` (``zupt_acc_std_mps2``, ``zupt_gyro_dps``): the
        filter and the self-test make theirs here."""
        return cls(acc_std_mps2=loc.zupt_acc_std_mps2, gyro_dps=loc.zupt_gyro_dps)

    # ------------------------------------------------------------------ inputs

    def add_speed(self, t_ns: int, speed_mps: float) -> None:
        if math.isfinite(speed_mps):
            self._speed = (int(t_ns), float(speed_mps))

    def add_imu(self, t_ns: int, w, f, gyro_bias=None) -> bool:
        """One sample; ``gyro_bias`` (rad/s, vehicle frame) if known. Returns ``still``."""
        self._t_ns = int(t_ns)
        s, ss, ssw, win = self._s, self._ss, self._ssw, self._win
        w0, w1, w2 = w
        f0, f1, f2 = f
        win.append((w0, w1, w2, f0, f1, f2))
        s[0] += w0; s[1] += w1; s[2] += w2; s[3] += f0; s[4] += f1; s[5] += f2  # noqa: E702
        ss[0] += f0 * f0; ss[1] += f1 * f1; ss[2] += f2 * f2  # noqa: E702
        ssw[0] += w0 * w0; ssw[1] += w1 * w1; ssw[2] += w2 * w2  # noqa: E702
        if len(win) > WINDOW_SAMPLES:
            o = win.popleft()
            for i in range(6):
                s[i] -= o[i]
            for i in range(3):
                ss[i] -= o[3 + i] * o[3 + i]
                ssw[i] -= o[i] * o[i]
        self._since_resum += 1
        if self._since_resum >= RESUM_SAMPLES:
            self._resum()
        self.still = self._judge(gyro_bias)
        if self.still:
            self.run_n += 1
            rf, rw = self._run_f, self._run_w
            rf[0] += f0; rf[1] += f1; rf[2] += f2  # noqa: E702
            rw[0] += w0; rw[1] += w1; rw[2] += w2  # noqa: E702
        else:
            self.reset_run()
        return self.still

    def reset_run(self) -> None:
        self.run_n = 0
        self._run_f = [0.0, 0.0, 0.0]
        self._run_w = [0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ window statistics

    @property
    def n(self) -> int:
        return len(self._win)

    @property
    def mean_w(self) -> tuple[float, float, float]:
        k = 1.0 / max(len(self._win), 1)
        return self._s[0] * k, self._s[1] * k, self._s[2] * k

    @property
    def mean_f(self) -> tuple[float, float, float]:
        k = 1.0 / max(len(self._win), 1)
        return self._s[3] * k, self._s[4] * k, self._s[5] * k

    @property
    def spread_f(self) -> float:
        """The largest per-axis standard deviation of the specific force over the window."""
        return self._spread(self._ss, 3)

    @property
    def spread_w(self) -> float:
        """The largest per-axis standard deviation of the angular rate over the window."""
        return self._spread(self._ssw, 0)

    @property
    def run_mean_f(self) -> tuple[float, float, float]:
        k = 1.0 / max(self.run_n, 1)
        return self._run_f[0] * k, self._run_f[1] * k, self._run_f[2] * k

    @property
    def run_mean_w(self) -> tuple[float, float, float]:
        k = 1.0 / max(self.run_n, 1)
        return self._run_w[0] * k, self._run_w[1] * k, self._run_w[2] * k

    @property
    def acc_limit_mps2(self) -> float:
        """The spread below which the window may be rest."""
        return self.acc_std_mps2 if self.floor_mps2 is None else max(self.acc_std_mps2, VIBRATION_MARGIN * self.floor_mps2)

    def mean_tolerance_mps2(self, base_mps2: float) -> float:
        """How far a window mean may stray at rest: ``base_mps2``, or what the learnt vibration
        leaves in a window mean if that is more."""
        return max(base_mps2, MEAN_VIBRATION_FRACTION * (self.floor_mps2 or 0.0))

    def gnss_speed(self) -> float | None:
        """The GNSS speed if recent."""
        if self._speed is None or abs(self._t_ns - self._speed[0]) > SPEED_MAX_AGE_S * 1e9:
            return None
        return self._speed[1]

    def why(self) -> str:
        """What keeps the verdict at "moving", in words (empty while still)."""
        # (the reasons are formatted here, not per sample: a moving tractor has some at every sample)
        return "" if self.still else ", ".join(r if isinstance(r, str) else r[0].format(*r[1:]) for r in self._reason)

    # ------------------------------------------------------------------ the rule

    def _spread(self, sq, off: int) -> float:
        n = len(self._win)
        if n < 2:
            return 0.0
        s = self._s
        return math.sqrt(max(0.0, max((sq[i] - s[off + i] * s[off + i] / n) / n for i in range(3))))

    def _resum(self) -> None:
        self._since_resum = 0
        win = self._win
        self._s = [sum(x[i] for x in win) for i in range(6)]
        self._ss = [sum(x[3 + i] * x[3 + i] for x in win) for i in range(3)]
        self._ssw = [sum(x[i] * x[i] for x in win) for i in range(3)]

    def _judge(self, gyro_bias) -> bool:
        n = len(self._win)
        if n < MIN_SAMPLES:
            self._reason = [f"only {n} IMU samples so far"]
            return False
        reason = []
        speed = self.gnss_speed()
        wm = self.mean_w
        if gyro_bias is None:
            lim_w = max(self.gyro_radps, math.radians(UNKNOWN_BIAS_GYRO_DPS))
            wx, wy, wz = wm
        else:
            lim_w = self.gyro_radps
            wx, wy, wz = wm[0] - gyro_bias[0], wm[1] - gyro_bias[1], wm[2] - gyro_bias[2]
        rate = math.sqrt(wx * wx + wy * wy + wz * wz)
        spread = self.spread_f
        if speed is not None and speed > self.moving_speed_mps:
            reason.append(("GNSS speed {:.2f} m/s", speed))
        if rate >= lim_w:
            reason.append(("turning at {:.1f} °/s", math.degrees(rate)))
        if speed is not None and speed <= self.moving_speed_mps and rate < lim_w and n >= WINDOW_SAMPLES:
            # the GNSS says it stands: the spread now is the vibration floor at this mount
            fl = self.floor_mps2
            self.floor_mps2 = spread if fl is None else fl + self._floor_alpha * (spread - fl)
        lim_f = self.acc_limit_mps2
        if spread >= lim_f:
            reason.append(("acceleration spread {:.2f} m/s² (rest below {:.2f})", spread, lim_f))
        if self.run_n >= WINDOW_SAMPLES:
            mf, rf = self.mean_f, self.run_mean_f
            d = math.sqrt((mf[0] - rf[0]) ** 2 + (mf[1] - rf[1]) ** 2 + (mf[2] - rf[2]) ** 2)
            lim_m = self.mean_tolerance_mps2(MEAN_STEADY_MPS2)
            if d >= lim_m:
                reason.append(("acceleration changing by {:.2f} m/s²", d))
        self._reason = reason
        return not reason


__all__ = ["StandstillDetector", "GNSS_MOVING_MPS", "MEAN_STEADY_MPS2", "MEAN_VIBRATION_FRACTION", "MIN_SAMPLES",
           "VIBRATION_MARGIN", "WINDOW_SAMPLES"]
