"""Robot-to-ultrasound registration filter (thesis section 4.1.1, Eqs. 4.2 and 4.5-4.12).

Every tracked instrument pose gives a sample of the registration,
``robot_from_us = inv(us_from_instr @ instr_from_wrist @ wrist_from_robot)``
(Eq. 4.2), split into a translation ``t`` and a unit quaternion ``q``
(Eqs. 4.5-4.7, scalar first; :func:`echoguide.geometry.rotation_to_quaternion`).
Samples are grouped by leader-follower clustering: a sample joins the first
cluster whose mean translation is within ``3 sigma_t`` (Eq. 4.8) and whose mean
rotation is within ``3 sigma_theta`` (Eq. 4.9); otherwise it starts a new
cluster. A cluster's mean is the translation mean (Eq. 4.10) and the
sign-aligned normalised quaternion barycenter (Eq. 4.11). The estimate is the
mean of the largest cluster (Eq. 4.12), so outliers from misidentified
markers are outvoted instead of averaged in.

Beyond the thesis, for a probe that drifts or is pressed on a moving heart
wall (its section 4.4), clusters can forget: ``window`` keeps only each
cluster's newest samples, so the estimate follows a slowly changing
registration.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from echoguide import geometry

__all__ = ["RegistrationFilter", "RegistrationEstimate", "registration_sample"]


def registration_sample(us_from_instr: np.ndarray, instr_from_wrist: np.ndarray,
                        wrist_from_robot: np.ndarray) -> np.ndarray:
    """One ``robot_from_us`` sample from Eq. 4.2 (all 4x4 rigid transforms)."""
    return geometry.invert_transform(geometry.compose(us_from_instr, instr_from_wrist, wrist_from_robot))


@dataclass(frozen=True)
class RegistrationEstimate:
    """The filtered registration and the state of its winning cluster."""

    robot_from_us: np.ndarray
    translation_mm: np.ndarray
    quaternion: np.ndarray
    cluster_size: int
    cluster_sizes: tuple[int, ...]
    spread_mm: float
    """RMS distance of the winning cluster's translations from their mean."""
    spread_deg: float
    """Angular spread of the winning cluster (degrees): 2 asin of the RMS of sin(angle / 2) to the mean
    rotation, the RMS angle for small spreads."""


class _Cluster:
    """One cluster's running sums, so that adding a sample costs O(1) however long the run.

    A live demo adds 25 samples a second for hours; recomputing the means
    (and the spread) over every stored sample made each addition, done under
    the servo's lock, grow without bound. Quaternions are sign-aligned with
    the cluster's mean as they arrive (Eq. 4.11's barycenter); with a
    ``window`` the samples it holds are kept so the oldest can be subtracted.
    """

    def __init__(self, t: np.ndarray, q: np.ndarray, window: int | None) -> None:
        self.window = window
        self._held: deque = deque()  # (t, aligned q), only with a window
        self._n = 0
        self._t_sum = np.zeros(3)
        self._tt_sum = 0.0
        self._q_sum = np.zeros(4)
        self._qq_sum = np.zeros((4, 4))
        self.q_mean = np.asarray(q, dtype=float) / np.linalg.norm(q)
        self.add(t, q)

    def _accumulate(self, t: np.ndarray, q: np.ndarray, sign: float) -> None:
        self._n += int(sign)
        self._t_sum += sign * t
        self._tt_sum += sign * float(t @ t)
        self._q_sum += sign * q
        self._qq_sum += sign * np.outer(q, q)

    def add(self, t: np.ndarray, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float) / np.linalg.norm(q)
        if float(q @ self.q_mean) < 0.0:
            q = -q
        self._accumulate(t, q, 1.0)
        if self.window is not None:
            self._held.append((t, q))
            if len(self._held) > self.window:
                self._accumulate(*self._held.popleft(), -1.0)
        self.t_mean = self._t_sum / self._n  # Eq. 4.10
        self.q_mean = self._q_sum / np.linalg.norm(self._q_sum)  # Eq. 4.11 (sign-aligned)

    @property
    def spread_mm(self) -> float:
        """RMS distance of the translations from their mean (mm)."""
        return math.sqrt(max(0.0, self._tt_sum / self._n - float(self.t_mean @ self.t_mean)))

    @property
    def spread_deg(self) -> float:
        """Rotation spread (degrees): 2 asin of the RMS of sin(angle / 2) to the mean rotation."""
        cos2 = float(self.q_mean @ self._qq_sum @ self.q_mean) / self._n  # mean cos^2(angle / 2)
        return math.degrees(2.0 * math.asin(math.sqrt(min(1.0, max(0.0, 1.0 - cos2)))))

    def __len__(self) -> int:
        return self._n


class RegistrationFilter:
    """Leader-follower clustering of ``robot_from_us`` samples (thesis Eqs. 4.8-4.12).

    Parameters
    ----------
    sigma_t_mm, sigma_theta_deg : float
        Instrument tracking accuracy (thesis: 1.8 mm, 1.1 degrees); a sample
        joins a cluster within 3 sigma in both translation and rotation.
    window : int or None
        Keep only each cluster's newest ``window`` samples (a drifting probe);
        None keeps all (the thesis' static probe).
    max_clusters : int
        Bound on memory: the smallest, oldest clusters are dropped beyond it.
    """

    def __init__(self, *, sigma_t_mm: float = 1.8, sigma_theta_deg: float = 1.1, window: int | None = None,
                 max_clusters: int = 64) -> None:
        if not (math.isfinite(sigma_t_mm) and sigma_t_mm > 0):
            raise ValueError(f"sigma_t_mm must be positive, got {sigma_t_mm}")
        if not (math.isfinite(sigma_theta_deg) and sigma_theta_deg > 0):
            raise ValueError(f"sigma_theta_deg must be positive, got {sigma_theta_deg}")
        if window is not None and (int(window) != window or window < 1):
            raise ValueError(f"window must be a positive int or None, got {window!r}")
        if int(max_clusters) < 1:
            raise ValueError(f"max_clusters must be >= 1, got {max_clusters}")
        self.gate_t_mm = 3.0 * float(sigma_t_mm)
        self.gate_theta_rad = 3.0 * math.radians(float(sigma_theta_deg))
        self.window = None if window is None else int(window)
        self.max_clusters = int(max_clusters)
        self._clusters: list[_Cluster] = []

    def __len__(self) -> int:
        """Number of samples held."""
        return sum(len(c) for c in self._clusters)

    @property
    def cluster_sizes(self) -> tuple[int, ...]:
        return tuple(len(c) for c in self._clusters)

    def reset(self) -> None:
        self._clusters = []

    def add(self, robot_from_us: np.ndarray) -> RegistrationEstimate:
        """Add one sample (4x4 rigid ``robot_from_us``); returns the updated estimate."""
        T = np.asarray(robot_from_us, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"robot_from_us must be a finite (4, 4) transform, got shape {T.shape}")
        if not geometry.is_rigid(T, 1e-6):
            raise ValueError("robot_from_us must be rigid (orthonormal rotation, last row 0 0 0 1)")
        t = T[:3, 3].copy()
        q = geometry.rotation_to_quaternion(T[:3, :3])
        for c in self._clusters:  # leader-follower: the first matching cluster takes it
            if (np.linalg.norm(t - c.t_mean) < self.gate_t_mm  # Eq. 4.8
                    and geometry.quaternion_angle_rad(q, c.q_mean) < self.gate_theta_rad):  # Eq. 4.9
                c.add(t, q)
                break
        else:
            self._clusters.append(_Cluster(t, q, self.window))
            if len(self._clusters) > self.max_clusters:
                smallest = min(range(len(self._clusters) - 1), key=lambda i: len(self._clusters[i]))
                del self._clusters[smallest]
        return self.estimate()

    def add_pose(self, us_from_instr: np.ndarray, instr_from_wrist: np.ndarray,
                 wrist_from_robot: np.ndarray) -> RegistrationEstimate:
        """Add the sample of Eq. 4.2 for one tracked instrument pose and the robot's kinematics."""
        return self.add(registration_sample(us_from_instr, instr_from_wrist, wrist_from_robot))

    def estimate(self) -> RegistrationEstimate:
        """The largest cluster's mean (Eq. 4.12). Raises ValueError before the first sample."""
        if not self._clusters:
            raise ValueError("no registration samples yet")
        best = max(self._clusters, key=len)  # ties: the oldest cluster
        R = geometry.quaternion_to_rotation(best.q_mean)
        T = geometry.make_transform(R, best.t_mean)
        return RegistrationEstimate(robot_from_us=T, translation_mm=best.t_mean.copy(), quaternion=best.q_mean.copy(),
                                    cluster_size=len(best), cluster_sizes=self.cluster_sizes,
                                    spread_mm=best.spread_mm, spread_deg=best.spread_deg)
