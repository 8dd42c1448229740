"""Port kinematics (Eq. 4.14) and the PD wrist controller (Eq. 4.16) with the safety a real robot needs.

The target is found in the ultrasound frame and mapped to the robot by the
registration filter (Eq. 4.13). Through a port at ``p_port`` the wrist must
sit at ``w = p + L (p_port - p) / |p_port - p|`` so that a shaft of length
``L`` reaches the target ``p`` (Eq. 4.14). The controller computes
``F = kp (w - p_wrist) - kd v_wrist`` (Eq. 4.16) at 1 kHz, then enforces:

* a workspace box for the commanded wrist position;
* a velocity limit (above it the command becomes pure braking);
* a force limit (the force vector is scaled, keeping its direction);
* a watchdog: when the newest target is older than ``max_target_age_s`` or
  tracking is lost, the wrist holds where it was when the target was last
  valid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide.devices.port_kinematics import wrist_target_mm

__all__ = ["wrist_target_mm", "TargetCommand", "ControlOutput", "PDController"]


@dataclass(frozen=True)
class TargetCommand:
    """A desired wrist position (robot frame, mm) and the acquisition time of the volume it came from.

    ``velocity_mm_s`` is an optional desired wrist velocity (robot frame, mm/s)
    for feed-forward: with it the damping term becomes ``kd (v_target - v)``;
    without it (the thesis' Eq. 4.16) ``kd (0 - v)``. ``acceleration_mm_s2``: the desired wrist
    acceleration (robot frame, mm/s^2), for a model-based feed-forward
    (:class:`echoguide.robot.feedforward.FeedForwardController`); the PD controller ignores it.
    """

    wrist_mm: np.ndarray
    timestamp_s: float
    valid: bool = True
    velocity_mm_s: np.ndarray | None = None
    acceleration_mm_s2: np.ndarray | None = None


@dataclass(frozen=True)
class ControlOutput:
    """The commanded force and why; the wrist set point it servos toward (for a position-commanded robot).

    ``wrist_goal_mm`` / ``wrist_goal_velocity_mm_s``: the (workspace-clamped)
    wrist target, or the held point, and its feed-forward velocity (robot
    frame); None where the caller built the output by hand.
    """

    force_N: np.ndarray
    mode: str  # "tracking" | "hold"
    reason: str = ""
    wrist_goal_mm: np.ndarray | None = None
    wrist_goal_velocity_mm_s: np.ndarray | None = None


class PDController:
    """Eq. 4.16 with force, velocity and workspace limits and a stale-target watchdog.

    Parameters
    ----------
    kp_N_per_mm, kd_N_per_mm_s : gains (thesis: 0.22 N/mm and 0.005 N/(mm/s)).
    max_force_N : force norm limit.
    max_speed_mm_s : above this wrist speed the command brakes (-kd v, no attraction).
    workspace_min_mm, workspace_max_mm : (3,) box the commanded wrist is clamped into.
    max_target_age_s : older targets trigger the hold (default 200 ms).
    hold_kd_N_per_mm_s : damping while holding. The tracking gains are
        underdamped (damping ratio 0.35 on the 0.228 kg Phantom), so a hold
        with them would overshoot by millimetres from a fast move; the
        default 0.014 N/(mm/s) is close to critical damping,
        ``2 sqrt(kp m)``, for that plant.
    """

    def __init__(self, *, kp_N_per_mm: float = 0.22, kd_N_per_mm_s: float = 0.005, max_force_N: float = 6.0,
                 max_speed_mm_s: float = 500.0, workspace_min_mm=(-150.0, -150.0, -150.0),
                 workspace_max_mm=(150.0, 150.0, 150.0), max_target_age_s: float = 0.2,
                 hold_kd_N_per_mm_s: float = 0.014) -> None:
        for name, v in (("kp_N_per_mm", kp_N_per_mm), ("max_force_N", max_force_N),
                        ("max_speed_mm_s", max_speed_mm_s), ("max_target_age_s", max_target_age_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        for name, v in (("kd_N_per_mm_s", kd_N_per_mm_s), ("hold_kd_N_per_mm_s", hold_kd_N_per_mm_s)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        self.hold_kd = float(hold_kd_N_per_mm_s)
        lo = np.asarray(workspace_min_mm, dtype=float).reshape(3)
        hi = np.asarray(workspace_max_mm, dtype=float).reshape(3)
        if not np.all(lo < hi):
            raise ValueError("workspace_min_mm must be below workspace_max_mm on every axis")
        self.kp, self.kd = float(kp_N_per_mm), float(kd_N_per_mm_s)
        self.max_force_N, self.max_speed_mm_s = float(max_force_N), float(max_speed_mm_s)
        self.workspace = (lo, hi)
        self.max_target_age_s = float(max_target_age_s)
        self._hold_mm: np.ndarray | None = None

    def force(self, t_s: float, wrist_mm, velocity_mm_s, target: TargetCommand | None) -> ControlOutput:
        """One control step at time ``t_s`` from the encoder state and the newest target."""
        x = np.asarray(wrist_mm, dtype=float).reshape(3)
        v = np.asarray(velocity_mm_s, dtype=float).reshape(3)
        reason = ""
        v_goal = 0.0
        if target is None or not target.valid:
            reason = "no valid target (tracking lost)"
        elif t_s - target.timestamp_s > self.max_target_age_s:
            reason = f"target {1e3 * (t_s - target.timestamp_s):.0f} ms old (limit {1e3 * self.max_target_age_s:.0f})"
        if reason:
            if self._hold_mm is None:
                self._hold_mm = x.copy()
            goal, mode = self._hold_mm, "hold"
        else:
            self._hold_mm = None
            goal, mode = np.clip(np.asarray(target.wrist_mm, dtype=float), *self.workspace), "tracking"
            if target.velocity_mm_s is not None:
                v_goal = np.asarray(target.velocity_mm_s, dtype=float).reshape(3)
        speed = float(np.linalg.norm(v))
        if speed > self.max_speed_mm_s:
            f = -self.kd * v  # brake only
            reason = reason or f"speed {speed:.0f} mm/s over the limit"
        elif mode == "hold":
            f = self.kp * (goal - x) - self.hold_kd * v  # brake onto the held point without ringing
        else:
            f = self.kp * (goal - x) + self.kd * (v_goal - v)  # Eq. 4.16 (v_goal = 0 without feed-forward)
            ff = self._feedforward_N(target)
            if ff is not None:
                f = f + ff
        n = float(np.linalg.norm(f))
        if n > self.max_force_N:
            f = f * (self.max_force_N / n)
        v_out = np.zeros(3) if np.isscalar(v_goal) else np.asarray(v_goal, dtype=float)
        return ControlOutput(f, mode, reason, np.asarray(goal, dtype=float).copy(), v_out)

    def _feedforward_N(self, target: TargetCommand) -> np.ndarray | None:
        """A model-based force added in tracking mode (before the force limit); None here (the thesis' PD)."""
        return None
