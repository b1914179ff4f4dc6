"""When to take a camera frame: the still detector and the triggers.

Units: the TCP pose is a UR pose `[x, y, z, rx, ry, rz]` (metres, rotation vector in radians) of
`T_base_tcp`, its speed the base-frame twist `[v; w]` (m/s, rad/s); times in seconds. Tolerances
are given in metres and degrees, speeds in m/s and deg/s.

Pure core, no I/O: `StillDetector` (how long the arm has been at rest), `Trigger` (still, interval
or key: whether to take a frame now).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.se3 import so3_exp, so3_log


class StillDetector:
    """How long the TCP has stayed within `tol_m` / `tol_deg` of where it came to rest and, where the
    controller reports its speed, below `max_speed_m_s` / `max_speed_deg_s`: an arm that has just
    begun to accelerate has not yet left the position tolerance, but its speed already shows it."""

    def __init__(self, tol_m: float = 0.5e-3, tol_deg: float = 0.1, max_speed_m_s: float = 1e-3,
                 max_speed_deg_s: float = 0.5):
        self.tol_m, self.tol_rad = tol_m, math.radians(tol_deg)
        self.max_v, self.max_w = max_speed_m_s, math.radians(max_speed_deg_s)
        self.anchor = None
        self.R_anchor_T = None
        self.t_anchor = None

    def reset(self):
        self.anchor = None

    def update(self, t: float, pose, speed=None) -> float:
        p = np.asarray(pose, dtype=float)
        if self.anchor is None or self._moving(speed) or self._moved(p):
            self.anchor, self.t_anchor = p, t
            self.R_anchor_T = so3_exp(p[3:]).T
        return t - self.t_anchor

    def _moving(self, speed) -> bool:
        if speed is None:
            return False
        v = np.asarray(speed, dtype=float)
        return bool(np.linalg.norm(v[:3]) > self.max_v or np.linalg.norm(v[3:6]) > self.max_w)

    def _moved(self, p: np.ndarray) -> bool:
        if np.linalg.norm(p[:3] - self.anchor[:3]) > self.tol_m:
            return True
        if np.array_equal(p[3:], self.anchor[3:]):
            return False                      # at rest the controller repeats the same pose
        R = self.R_anchor_T @ so3_exp(p[3:])
        return float(np.linalg.norm(so3_log(R))) > self.tol_rad


class Trigger:
    """When to take a frame. `still`: once per rest of at least `still_s` (re-armed when the arm
    moves); `interval`: every `interval_s`; `key`: on each key press. Never while the arm is
    safety-stopped or the robot stream is stale (captures are paused then)."""

    MODES = ("still", "interval", "key")

    def __init__(self, mode: str = "still", interval_s: float = 1.0, still_s: float = 1.0):
        if mode not in self.MODES:
            raise InputError(f"trigger must be one of {', '.join(self.MODES)}, got {mode!r}",
                             field="--trigger")
        if interval_s < 0 or still_s <= 0:
            raise InputError("interval_s must be >= 0 and still_s > 0", field="--interval-s/--still-s")
        self.mode, self.interval_s, self.still_s = mode, interval_s, still_s
        self.armed = True
        self.last_take: float | None = None
        self.pending_keys = 0

    def key(self):
        self.pending_keys += 1

    def decide(self, now: float, still_for_s: float, paused: bool) -> bool:
        if self.mode == "still" and still_for_s < self.still_s:
            self.armed = True      # moving again (or not yet rested long enough): re-arm
        if paused:
            return False
        if self.mode == "still":
            take = self.armed and still_for_s >= self.still_s
            if take:
                self.armed = False
        elif self.mode == "interval":
            take = self.last_take is None or now - self.last_take >= self.interval_s
        else:
            take = self.pending_keys > 0
            if take:
                self.pending_keys -= 1
        if take:
            self.last_take = now
        return take
