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

__all__ = ["RegistrationFilter", "RegistrationEstimate", "TrajectoryRegistrationFilter", "registration_sample"]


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
                 wrist_from_robot: np.ndarray, *, t_s: float | None = None) -> RegistrationEstimate:
        """Add the sample of Eq. 4.2 for one tracked instrument pose and the robot's kinematics.

        ``t_s`` (the acquisition time) is accepted for the interface shared with
        :class:`TrajectoryRegistrationFilter` and not used: the window counts samples.
        """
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


class TrajectoryRegistrationFilter:
    """``robot_from_us`` from a sliding window of tip positions and shaft axes, without the marker roll.

    Beyond the thesis. Eq. 4.2 takes the rotation of every sample from the
    instrument's full pose, whose roll comes from the passive markers: a roll
    read-out biased by a few degrees (the helix is located a tenth of a
    millimetre off) biases the registration's rotation by as much, about the
    shaft axis. The servo's own motion makes that rotation observable without
    the roll: the tip moves with the target (its displacements perpendicular
    to the shaft fix the rotation about it) and the shaft axis is measured in
    both frames. Over the newest ``window_s`` seconds of samples this filter
    solves Wahba's problem

        max_R  tr(R^T B),  B = sum dp_r dp_u^T / sigma_tip^2 + sum a_r a_u^T / sigma_axis^2 + R_prior / (2 sigma_prior^2)

    (``dp``: tip positions about their window mean, robot and us frames;
    ``a``: unit shaft axes; ``R_prior``: the rotation of the thesis'
    clustered estimate, Eqs. 4.8-4.12, over the same samples) by SVD, and fits
    the translation ``t(t) = t0 + v (t - t_mean)`` to ``p_r - R p_u``
    (``drift=True``: a probe sliding on the chest or pressed by the heart wall
    moves the registration during the window), reported at the newest
    sample's time. The weak prior only decides what the motion leaves
    unobserved (a tip that does not move, or moves along the shaft), where the
    estimate falls back on the thesis' rotation. Samples whose tip residual
    exceeds ``max(3 x median, min_gate_mm)`` or whose axis disagrees by more
    than ``max(3 x median, min_gate_deg)`` are dropped and the fit is repeated
    (a misidentified tip marker).

    Parameters
    ----------
    window_s : float
        Length of the sliding window (s); samples older than the newest minus
        this are forgotten. It must hold a few cardiac cycles.
    sigma_tip_mm, sigma_axis_deg : float
        Tip and axis tracking noise, weighting the two kinds of evidence.
    sigma_prior_deg : float
        Confidence in the full-pose (marker roll) rotation; large, so that it
        only fills in what the motion does not observe.
    drift : bool
        Fit a translation that changes linearly over the window.
    min_gate_mm, min_gate_deg : float
        Floors of the outlier gates.
    max_samples : int
        Bound on memory and on the cost of one update.
    """

    def __init__(self, *, window_s: float = 8.0, sigma_tip_mm: float = 0.3, sigma_axis_deg: float = 1.5,
                 sigma_prior_deg: float = 10.0, drift: bool = True, min_gate_mm: float = 1.0,
                 min_gate_deg: float = 3.0, max_samples: int = 400) -> None:
        for name, v in (("window_s", window_s), ("sigma_tip_mm", sigma_tip_mm), ("sigma_axis_deg", sigma_axis_deg),
                        ("sigma_prior_deg", sigma_prior_deg), ("min_gate_mm", min_gate_mm),
                        ("min_gate_deg", min_gate_deg)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if int(max_samples) != max_samples or max_samples < 3:
            raise ValueError(f"max_samples must be an int >= 3, got {max_samples!r}")
        self.window_s = float(window_s)
        self.w_tip = 1.0 / float(sigma_tip_mm) ** 2
        self.w_axis = 1.0 / math.radians(float(sigma_axis_deg)) ** 2
        self.w_prior = 1.0 / math.radians(float(sigma_prior_deg)) ** 2
        self.drift = bool(drift)
        self.min_gate_mm = float(min_gate_mm)
        self.min_gate_rad = math.radians(float(min_gate_deg))
        self.max_samples = int(max_samples)
        # rows [lo, hi) of a buffer twice the window's capacity, compacted when full (amortised O(1)
        # appends, and the window is one contiguous view): t_s, tip_us, axis_us, tip_robot, axis_robot
        self._buf = np.empty((2 * self.max_samples, 13))
        self._lo = self._hi = 0
        # the thesis' clustering (Eqs. 4.8-4.12) over about the same window gives the prior rotation
        self._prior = RegistrationFilter(window=max(3, round(25.0 * self.window_s)))
        self._n_added = 0
        self._estimate: RegistrationEstimate | None = None

    def __len__(self) -> int:
        """Number of samples in the window."""
        return self._hi - self._lo

    @property
    def cluster_sizes(self) -> tuple[int, ...]:
        return () if self._estimate is None else self._estimate.cluster_sizes

    def reset(self) -> None:
        self._lo = self._hi = 0
        self._prior.reset()
        self._n_added = 0
        self._estimate = None

    def add_pose(self, us_from_instr: np.ndarray, instr_from_wrist: np.ndarray, wrist_from_robot: np.ndarray,
                 *, t_s: float | None = None) -> RegistrationEstimate:
        """Add one tracked instrument pose and the robot's kinematics at its acquisition time.

        ``t_s``: the volume's acquisition time (s); None counts samples at
        25 per second. Returns the updated estimate.
        """
        us_from_instr = np.asarray(us_from_instr, dtype=float)
        robot_from_instr = geometry.invert_transform(geometry.compose(instr_from_wrist, wrist_from_robot))
        for name, T in (("us_from_instr", us_from_instr), ("robot_from_instr", robot_from_instr)):
            if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not geometry.is_rigid(T, 1e-6):
                raise ValueError(f"{name} must be a finite rigid (4, 4) transform")
        t = self._n_added / 25.0 if t_s is None else float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s}")
        if self._hi > self._lo and t < self._buf[self._hi - 1, 0]:
            raise ValueError(f"samples must arrive in time order: t_s {t} before {self._buf[self._hi - 1, 0]}")
        self._n_added += 1
        prior = self._prior.add(robot_from_instr @ geometry.invert_transform(us_from_instr))  # Eq. 4.2
        if self._hi == len(self._buf):
            n = self._hi - self._lo
            self._buf[:n] = self._buf[self._lo:self._hi]
            self._lo, self._hi = 0, n
        row = self._buf[self._hi]
        row[0] = t
        row[1:4], row[4:7] = us_from_instr[:3, 3], us_from_instr[:3, 2]
        row[7:10], row[10:13] = robot_from_instr[:3, 3], robot_from_instr[:3, 2]
        self._hi += 1
        self._lo = max(self._lo, self._hi - self.max_samples)
        self._lo += int(np.searchsorted(self._buf[self._lo:self._hi, 0], t - self.window_s))
        self._estimate = self._fit(prior.robot_from_us[:3, :3])
        return self._estimate

    def estimate(self) -> RegistrationEstimate:
        """The newest estimate. Raises ValueError before the first sample."""
        if self._estimate is None:
            raise ValueError("no registration samples yet")
        return self._estimate

    def _fit(self, R_prior: np.ndarray) -> RegistrationEstimate:
        w = self._buf[self._lo:self._hi]
        t, p_u, a_u, p_r, a_r = w[:, 0], w[:, 1:4], w[:, 4:7], w[:, 7:10], w[:, 10:13]
        keep = np.ones(len(t), dtype=bool)
        for _ in range(3):
            R, t0, v, t_mean = self._solve(t[keep], p_u[keep], a_u[keep], p_r[keep], a_r[keep], R_prior)
            res_mm = np.linalg.norm(p_r - p_u @ R.T - t0 - np.outer(t - t_mean, v), axis=1)
            res_rad = np.arccos(np.clip(np.einsum("ij,ij->i", a_r, a_u @ R.T), -1.0, 1.0))
            new = ((res_mm <= max(3.0 * float(np.median(res_mm[keep])), self.min_gate_mm))
                   & (res_rad <= max(3.0 * float(np.median(res_rad[keep])), self.min_gate_rad)))
            if new.sum() < 3 or np.array_equal(new, keep):
                break
            keep = new
        translation = t0 + (t[-1] - t_mean) * v
        T = geometry.make_transform(R, translation)
        n_in = int(keep.sum())
        return RegistrationEstimate(
            robot_from_us=T, translation_mm=translation, quaternion=geometry.rotation_to_quaternion(R),
            cluster_size=n_in, cluster_sizes=(n_in, len(t) - n_in),
            spread_mm=float(np.sqrt(np.mean(res_mm[keep] ** 2))),
            spread_deg=float(np.degrees(np.sqrt(np.mean(res_rad[keep] ** 2)))))

    def _solve(self, t, p_u, a_u, p_r, a_r, R_prior):
        """Rotation (Wahba by SVD), then the translation and its drift rate, two rounds."""
        t_mean = float(np.mean(t))
        dt = t - t_mean
        v = np.zeros(3)
        for _ in range(2 if self.drift and len(t) > 2 else 1):
            q = p_r - np.outer(dt, v)  # robot tips with the drift taken out
            B = (self.w_tip * (q - q.mean(axis=0)).T @ (p_u - p_u.mean(axis=0)) + self.w_axis * a_r.T @ a_u
                 + 0.5 * self.w_prior * R_prior)  # cost sum |r - R u|^2 w + w_prior angle^2: tr(R^T R_p) ~ 3 - angle^2
            U, _, Vt = np.linalg.svd(B)
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
            R = U @ D @ Vt
            offsets = p_r - p_u @ R.T  # t(t_i) for each sample
            t0 = offsets.mean(axis=0)
            if self.drift and len(t) > 2 and float(dt @ dt) > 0:
                v = dt @ (offsets - t0) / float(dt @ dt)
        return R, t0, v, t_mean
