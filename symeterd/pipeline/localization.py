"""Vehicle pose in the site frame from the IMU and GNSS (DESIGN §5, §6): the pose estimators.

Every estimator has the same interface (:class:`PoseEstimator`): ``update(msg)`` takes
:class:`~symeterd.messages.ImuSample` / :class:`~symeterd.messages.GnssFix` and returns the
:class:`~symeterd.messages.Pose` and :class:`~symeterd.messages.Event` messages it produced.
``[localization] estimator`` picks one (:func:`make_localizer`):

* ``eskf`` (the default): the error-state Kalman filter, :class:`~.eskf.EskfLocalizer`
  (inertial core in :mod:`.eskf_core`, its aiding updates in :mod:`.eskf_aiding`), with the
  start-up self-tests (:mod:`.selftest`) riding along;
* ``simple``: the IMU's own attitude + GNSS position, constant velocity between fixes,
  :class:`~.simple.Localizer` (the fallback).

Both screen GNSS fixes with :mod:`.gnss_fix`. The poses go into the mapping stage's
:class:`~.pose_history.PoseHistory`, which it interpolates per beam.
"""

from __future__ import annotations

from typing import Protocol

from .. import geo
from ..config import LocalizationConfig
from ..messages import Event, Pose
from .eskf import EskfLocalizer, lever_arm_filter
from .eskf_aiding import Apron
from .selftest import SelfTests
from .simple import Localizer


class PoseEstimator(Protocol):
    """What the localization worker needs from any pose filter."""

    def update(self, msg: object) -> list[Pose | Event]: ...

    def status(self) -> dict: ...

    def reset(self) -> None: ...


def make_localizer(cfg) -> PoseEstimator:
    """The pose estimator the config asks for (``[localization] estimator``)."""
    site = geo.SiteFrame.from_config(cfg.silo)
    loc = getattr(cfg, "localization", None) or LocalizationConfig()
    if loc.estimator == "simple":
        return Localizer(cfg.mounts, site, gnss=cfg.gnss)
    est = EskfLocalizer(cfg.mounts, site, gnss=cfg.gnss, loc=loc, apron=Apron.of(cfg.silo, cfg.tractor))
    if loc.selftests:
        est.selftest = SelfTests(cfg.mounts, loc, lever_arm_filter=lambda: lever_arm_filter(
            cfg.mounts, site, gnss=cfg.gnss, loc=loc),
            declination_deg=getattr(getattr(cfg, "imu", None), "magnetic_declination_deg", 0.0))
    return est


__all__ = ["PoseEstimator", "make_localizer"]
