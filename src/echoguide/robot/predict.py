"""Target motion prediction that cancels the imaging latency (issue 6; thesis 4.4, future work).

The thesis' robot lagged the valve by 100-130 ms: a target measured in a
volume is ~60 ms old when it reaches the controller, and the robot needs
another 30-50 ms to respond. A :class:`Predictor` takes the late measurements
(``update(t_s, position_mm)`` with ``t_s`` the acquisition time of the
volume) and, optionally, R-peaks of the EKG as they happen
(``observe_r_peak(t_s)``), and answers ``predict(t_s)`` for any future time:
the caller asks for ``t_s = now + expected robot response delay``, so the
horizon past the newest measurement follows the measured latency of each
result instead of a constant.

Predictors (:data:`PREDICTORS`, built by :func:`make_predictor`):

``"none"`` -- :class:`NoPrediction`
    The thesis' baseline: the newest measurement, zero velocity.
``"fourier-ekf"`` -- :class:`FourierEKF`
    A Fourier series of ``n_harmonics`` harmonics per axis in a cardiac
    phase whose rate (the heart rate) and value are estimated online, jointly
    with the coefficients, by an extended Kalman filter (in the style of
    Yuen et al., IJRR 2009). Start-up by a batch least-squares search over
    the heart rate; innovation gating; re-lock after rhythm disturbances.
``"ekg-fourier"`` -- :class:`EKGAidedFourier`
    The same model with the phase locked to R-peaks: phase ``k`` at the k-th
    R-peak, a systole set by the RR interval before the beat (as in the
    simulator), the beat length reset to a robust running RR estimate (a
    compensatory pause after a premature R-peak) at every R-peak and refined
    within the beat by the measurements, and no contraction predicted while
    an R-peak is overdue.

Model
-----
``p(t) = c + sum_h a_h cos(2 pi h theta(t)) + b_h sin(2 pi h theta(t))``,
``h = 1 .. n_harmonics``, with ``c, a_h, b_h`` (3,)-vectors (mm) and
``theta`` the phase in cycles. The EKF state is
``[theta, omega, c_x, a_x1, b_x1, ..., c_y, ..., c_z, ...]`` (``omega`` =
d theta / dt in cycles/s), size ``2 + 3 (1 + 2 n_harmonics)``; phase and
rate follow a constant-rate model with white phase and rate noise, the
coefficients random walks. Positions, velocities and accelerations are in
the frame of the measurements (robot or us; mm, mm/s, mm/s^2).

Real time
---------
``predict`` runs at up to 1 kHz: after every ``update`` the model is
tabulated on a 1024-point phase grid (value and first two phase
derivatives), so ``predict`` is a handful of float operations and a linear
interpolation in pure Python (a few microseconds; interpolation error below
0.01 mm for the 10-harmonic mitral template). ``update`` (25 Hz) costs one
EKF step on a 50-70-dimensional state, well under a millisecond; the
one-off start-up search (a batched least-squares fit over a heart-rate grid)
takes a few milliseconds.
"""

from __future__ import annotations

import abc
import logging
import math
import numbers
from collections import deque
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "PREDICTORS",
    "EKGAidedFourier",
    "FourierEKF",
    "NoPrediction",
    "Prediction",
    "Predictor",
    "make_predictor",
]

PREDICTORS = ("none", "fourier-ekf", "ekg-fourier")
"""Names accepted by :func:`make_predictor`."""

_TWO_PI = 2.0 * math.pi
_TABLE_SIZE = 1024
_HOLD_EPS = 0.02  # cycles before the next R-peak where an overdue beat waits
# A beat's systole is at most this fraction of it: the warp keeps a diastole in every beat (ventricular
# ejection ends well before the next R-peak at any rate: QT / RR stays under ~0.6 even at 180 bpm).
_SYSTOLE_MAX_FRACTION = 0.8
# The systole law's search (EKGAidedFourier): steps, the range of T60, and the least relative drop of the
# fit's residual that changes the law (below it the law is not identifiable from the samples).
_LAW_T60_STEP = 1.08
_LAW_B_STEP = 0.25
_LAW_T60_RANGE_S = (0.15, 0.6)
_LAW_MIN_GAIN = 0.03
_REFRACTORY_S = 0.15  # R-peaks closer than this to the previous one are ignored
_RATE_RANGE_HZ = (0.5, 3.4)  # heart rates searched at start-up (30..204 bpm)
_ACQUIRE_EVERY_S = 0.2  # start-up / re-acquisition attempts at most this often (s)
_PRIOR_MM = 8.0  # prior sd (mm) of a first-harmonic coefficient at start-up; harmonic h: /h


# --------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class Prediction:
    """A predicted target state.

    Attributes
    ----------
    t_s : float
        The time the prediction is for (s).
    position_mm : ndarray, shape (3,)
        Predicted position (mm), in the frame of the measurements.
    velocity_mm_s : ndarray, shape (3,)
        Predicted velocity (mm/s), same frame; zero for a fallback.
    acceleration_mm_s2 : ndarray, shape (3,)
        Predicted acceleration (mm/s^2), same frame; zero for a fallback.
    valid : bool
        True when the position comes from the predictor's model. False for
        a fallback: the newest measurement (a model that has not converged,
        has lost lock, or has been without measurements for longer than its
        ``max_gap_s``), or NaN before the first measurement.
        :class:`NoPrediction` is valid as soon as it has a measurement.
    """

    t_s: float
    position_mm: np.ndarray
    velocity_mm_s: np.ndarray
    acceleration_mm_s2: np.ndarray
    valid: bool


_NAN3 = (math.nan, math.nan, math.nan)


def _prediction(t_s, p, v, a, valid):
    return Prediction(t_s, np.array(p), np.array(v), np.array(a), valid)


# --------------------------------------------------------------------------
# validation


def _time(value, name):
    """A finite float time, else TypeError/ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number (s), got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def _position(value, name="position_mm"):
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be an array_like of 3 real numbers (mm)") from exc
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"{name} must be an array_like of 3 real numbers (mm), got dtype {arr.dtype}")
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def _positive(value, name, *, allow_zero=False):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be finite and {'>=' if allow_zero else '>'} 0, got {value}")
    return value


def _count(value, name, lo, hi):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    value = int(value)
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {value}")
    return value


# --------------------------------------------------------------------------
# interface


class Predictor(abc.ABC):
    """A target-motion predictor: late measurements in, predicted target state out.

    Call :meth:`update` with each tracked target position and the acquisition
    time of its volume (in any order of arrival; measurements older than the
    newest are dropped), :meth:`observe_r_peak` when the EKG detects an
    R-peak, and :meth:`predict` (up to 1 kHz, cheap) for the time the robot
    will act, ``now + response delay``. No global state; one instance per
    target.
    """

    name: str = ""

    @abc.abstractmethod
    def update(self, t_s, position_mm) -> bool:
        """Add a measurement of the target.

        Parameters
        ----------
        t_s : float
            Acquisition time (s) of the volume the position was tracked in.
        position_mm : array_like, shape (3,)
            Tracked target position (mm), robot or us frame (any one frame).

        Returns
        -------
        bool
            True if the measurement was used; False if it was dropped (not
            newer than the newest measurement, or rejected as an outlier).

        Raises
        ------
        TypeError, ValueError
            ``t_s`` not a finite real number; ``position_mm`` not 3 finite reals.
        """

    def observe_r_peak(self, t_s) -> bool:
        """An R-peak the EKG detected at time ``t_s`` (s). Ignored by default.

        Returns True if the predictor used it.
        """
        _time(t_s, "t_s")
        return False

    @abc.abstractmethod
    def predict(self, t_s, *, now_s=None) -> Prediction:
        """The predicted target state at time ``t_s`` (s).

        Meant for ``t_s`` at or after the newest measurement; earlier times
        return the model's estimate there. Deterministic: the same calls in
        the same order give the same predictions.

        Parameters
        ----------
        t_s : float
            Time (s) to predict for, typically ``now + response delay``.
        now_s : float, optional
            The current time (s): R-peaks are known up to it. Only
            :class:`EKGAidedFourier` uses it (to tell an overdue R-peak from
            one still to come); default ``t_s - assumed_horizon_s``.
        """

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget all measurements and R-peaks."""


class NoPrediction(Predictor):
    """The thesis' baseline: the newest measurement, zero velocity and acceleration.

    ``valid`` is False (and the position NaN) only before the first
    measurement.
    """

    name = "none"

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._t_last = -math.inf
        self._p = _NAN3

    def update(self, t_s, position_mm) -> bool:
        t_s = _time(t_s, "t_s")
        p = _position(position_mm)
        if t_s <= self._t_last:
            return False
        self._t_last = t_s
        self._p = (float(p[0]), float(p[1]), float(p[2]))
        return True

    def predict(self, t_s, *, now_s=None) -> Prediction:
        t_s = _time(t_s, "t_s")
        return _prediction(t_s, self._p, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), self._t_last > -math.inf)


# --------------------------------------------------------------------------
# the periodic model and its EKF


def _basis(theta, n_harmonics):
    """Basis ``[1, cos 2pi h theta, sin 2pi h theta, ...]`` and its theta-derivative, shape (1+2N,) each."""
    h = np.arange(1, n_harmonics + 1)
    ang = _TWO_PI * h * theta
    c, s = np.cos(ang), np.sin(ang)
    b = np.empty(1 + 2 * n_harmonics)
    db = np.empty(1 + 2 * n_harmonics)
    b[0], db[0] = 1.0, 0.0
    b[1::2], b[2::2] = c, s
    db[1::2], db[2::2] = -_TWO_PI * h * s, _TWO_PI * h * c
    return b, db


def _design(theta, n_harmonics):
    """Design matrix, shape ``theta.shape + (1 + 2N,)``."""
    theta = np.asarray(theta, dtype=np.float64)
    h = np.arange(1, n_harmonics + 1)
    ang = _TWO_PI * theta[..., None] * h
    out = np.empty(theta.shape + (1 + 2 * n_harmonics,))
    out[..., 0] = 1.0
    out[..., 1::2] = np.cos(ang)
    out[..., 2::2] = np.sin(ang)
    return out


def _phase_tables(n_harmonics):
    """Basis value, d/dtheta and d2/dtheta2 on the table grid, each (M+1, 1+2N)."""
    u = np.arange(_TABLE_SIZE + 1) / _TABLE_SIZE
    h = np.arange(1, n_harmonics + 1)
    w = _TWO_PI * h
    b0 = _design(u, n_harmonics)
    b1 = np.zeros_like(b0)
    b2 = np.zeros_like(b0)
    b1[:, 1::2], b1[:, 2::2] = -w * b0[:, 2::2], w * b0[:, 1::2]
    b2[:, 1::2], b2[:, 2::2] = -(w**2) * b0[:, 1::2], -(w**2) * b0[:, 2::2]
    return b0, b1, b2


class _PeriodicEKF:
    """EKF on ``[theta, omega, coef_x, coef_y, coef_z]``; coef = ``[c, a1, b1, ..., aN, bN]``."""

    def __init__(self, n_harmonics, meas_var, q_theta, q_omega, q_offset, q_coef):
        self.nh = n_harmonics
        self.p = 1 + 2 * n_harmonics
        self.n = 2 + 3 * self.p
        self.R = meas_var * np.eye(3)
        q_block = np.full(self.p, q_coef)
        q_block[0] = q_offset
        self.q = np.concatenate(([q_theta, q_omega], q_block, q_block, q_block))
        self.x = np.zeros(self.n)
        self.P = np.zeros((self.n, self.n))
        self.t = math.nan

    def init(self, t, theta, omega, coef, var_theta, var_omega, coef_cov):
        """Start at time t. coef: (3, p); coef_cov: (p, p), shared by the axes."""
        self.t = t
        self.x[:] = 0.0
        self.x[0], self.x[1] = theta, omega
        self.x[2:] = coef.reshape(-1)
        self.P[:] = 0.0
        self.P[0, 0], self.P[1, 1] = var_theta, var_omega
        for d in range(3):
            s = slice(2 + d * self.p, 2 + (d + 1) * self.p)
            self.P[s, s] = coef_cov

    @property
    def coef(self):
        return self.x[2:].reshape(3, self.p)

    def propagate(self, t, integrate=True):
        """Advance to time t: ``x0 += x1 dt`` if ``integrate`` (phase and rate), random walks."""
        dt = t - self.t
        if dt <= 0.0:
            return
        P = self.P
        if integrate:
            self.x[0] += self.x[1] * dt
            P[0, :] += dt * P[1, :]
            P[:, 0] += dt * P[:, 1]
        P[np.diag_indices(self.n)] += self.q * dt
        self.t = t

    def innovation(self, y, theta, j0, j1):
        """Innovation (3,), measurement Jacobian (3, n), innovation covariance (3, 3).

        ``theta`` is the phase at the measurement, ``j0, j1`` its derivatives
        with respect to ``x[0]`` and ``x[1]``.
        """
        b, db = _basis(theta, self.nh)
        C = self.coef
        H = np.zeros((3, self.n))
        g = C @ db
        H[:, 0] = g * j0
        H[:, 1] = g * j1
        for d in range(3):
            H[d, 2 + d * self.p : 2 + (d + 1) * self.p] = b
        nu = y - C @ b
        S = H @ self.P @ H.T + self.R
        return nu, H, S

    def correct(self, nu, H, S, r_scale=1.0, phase_only=False):
        """Kalman correction; ``phase_only`` updates ``x[0], x[1]`` and keeps the coefficients."""
        R = self.R
        if r_scale != 1.0:
            S = S + (r_scale - 1.0) * R
            R = r_scale * R
        PHt = self.P @ H.T
        K = np.linalg.solve(S, PHt.T).T
        if phase_only:  # coefficients as "consider" states: Joseph form with their gain zeroed
            K[2:] = 0.0
            IKH = np.eye(self.n) - K @ H
            self.x += K @ nu
            self.P = IKH @ self.P @ IKH.T + K @ R @ K.T
        else:
            self.x += K @ nu
            self.P -= K @ PHt.T
        self.P = 0.5 * (self.P + self.P.T)

    def inflate(self, var_theta, var_omega):
        self.P[0, 0] += var_theta
        self.P[1, 1] += var_omega


def _ls_fit(theta, y, n_harmonics, sigma_mm, prior_mm=_PRIOR_MM):
    """Bayesian least-squares Fourier fit at known phases.

    Gaussian prior: offset free, harmonic ``h`` coefficients zero-mean with
    standard deviation ``prior_mm / h`` (regularises a fit from few samples).
    Returns coef (3, p), residual rms (mm) and the posterior covariance of
    one axis' coefficients (p, p), shared by the three axes.
    """
    A = _design(theta, n_harmonics)
    h = np.repeat(np.arange(1, n_harmonics + 1), 2)
    prior_var = np.concatenate(([1e6], (prior_mm / h) ** 2))
    J = A.T @ A / sigma_mm**2 + np.diag(1.0 / prior_var)
    cov = np.linalg.inv(J)
    cov = 0.5 * (cov + cov.T)
    coef = (cov @ (A.T @ y) / sigma_mm**2).T
    resid = y - A @ coef.T
    return coef, float(np.sqrt(np.mean(np.sum(resid**2, axis=1) / 3.0))), cov


def _search_rate(t, y, n_harmonics, span_cycles_min):
    """Batch LS search of the fundamental frequency (Hz) of the samples; None if none fits."""
    T = t[-1] - t[0]
    tt = t - t[-1]
    f_hi = min(_RATE_RANGE_HZ[1], 0.5 * len(t) / T / 2.0)  # at least 2 samples per period (per 2 harmonics)
    f_lo = max(_RATE_RANGE_HZ[0], span_cycles_min / T)
    if f_hi <= f_lo:
        return None
    nc = min(4, n_harmonics)
    df = 1.0 / (6.0 * T * nc)
    fs = np.arange(f_lo, f_hi, df)

    def residuals(freqs, nh):
        A = _design(freqs[:, None] * tt[None, :], nh)  # (G, n, p)
        AtA = np.einsum("gni,gnj->gij", A, A)
        AtA += 1e-6 * len(t) * np.eye(A.shape[-1])
        Aty = np.einsum("gni,nd->gid", A, y)
        coef = np.linalg.solve(AtA, Aty)
        return float(np.sum(y * y)) - np.einsum("gid,gid->g", coef, Aty)

    coarse = residuals(fs, nc)
    f0 = fs[int(np.argmin(coarse))]
    fine = np.linspace(f0 - 1.5 * df, f0 + 1.5 * df, 25)
    fine = fine[(fine >= f_lo) & (fine <= f_hi)]
    nh = n_harmonics
    while nh > 1 and 2 * (1 + 2 * nh) > len(t):
        nh -= 1
    r = residuals(fine, nh)
    return float(fine[int(np.argmin(r))])


class _FourierBase(Predictor):
    """Shared machinery of the Fourier-series predictors (EKF, gating, tables, fallback)."""

    def __init__(self, *, n_harmonics=10, measurement_noise_mm=0.2, phase_noise=2e-4,
                 rate_noise_hz=0.05, offset_noise_mm=0.3, coef_noise_mm=0.05, gate=25.0,
                 max_rejections=3, max_gap_s=1.0, assumed_horizon_s=0.1):
        self.n_harmonics = _count(n_harmonics, "n_harmonics", 1, 20)
        self.measurement_noise_mm = _positive(measurement_noise_mm, "measurement_noise_mm")
        self.phase_noise = _positive(phase_noise, "phase_noise", allow_zero=True)
        self.rate_noise_hz = _positive(rate_noise_hz, "rate_noise_hz", allow_zero=True)
        self.offset_noise_mm = _positive(offset_noise_mm, "offset_noise_mm", allow_zero=True)
        self.coef_noise_mm = _positive(coef_noise_mm, "coef_noise_mm", allow_zero=True)
        self.gate = _positive(gate, "gate")
        self.max_rejections = _count(max_rejections, "max_rejections", 1, 1000)
        self.max_gap_s = _positive(max_gap_s, "max_gap_s")
        self.assumed_horizon_s = _positive(assumed_horizon_s, "assumed_horizon_s", allow_zero=True)
        self._tables = _phase_tables(self.n_harmonics)
        self.reset()

    # ---- state

    def reset(self) -> None:
        self._ekf = _PeriodicEKF(self.n_harmonics, self.measurement_noise_mm**2, self.phase_noise,
                                 self.rate_noise_hz**2, self.offset_noise_mm**2, self.coef_noise_mm**2)
        self._buf = deque(maxlen=200)  # (t, y) of recent measurements
        self._t_last = -math.inf
        self._p_last = _NAN3
        self._locked = False
        self._rejections = 0
        self._nis = 3.0  # running mean of the normalised innovation squared
        self._tab = None
        self.n_rejected = 0
        self.n_relocks = 0
        self._t_relock = -math.inf
        self._t_next_try = -math.inf

    @property
    def locked(self) -> bool:
        """True while the model is converged and used for predictions."""
        return self._locked

    def _make_table(self):
        b0, b1, b2 = self._tables
        C = self._ekf.coef
        # (M+1, 9) array; the 1 kHz predictions read two rows (a Python list of all 9225 values
        # cost ~0.35 ms per measurement, with the GIL held)
        self._tab = np.hstack([b0 @ C.T, b1 @ C.T, b2 @ C.T])
        self._tab_theta = float(self._ekf.x[0])
        self._tab_omega = float(self._ekf.x[1])
        self._tab_t = self._ekf.t

    def _unlock(self, why):
        if self._locked:
            logger.debug("%s: lost lock (%s)", self.name, why)
        self._locked = False
        self._tab = None

    # ---- measurement

    def update(self, t_s, position_mm) -> bool:
        t_s = _time(t_s, "t_s")
        y = _position(position_mm)
        if t_s <= self._t_last:
            return False
        self._t_last = t_s
        self._p_last = (float(y[0]), float(y[1]), float(y[2]))
        self._buf.append((t_s, y))
        if self._locked and t_s - self._ekf.t > self.max_gap_s:
            self._unlock("measurement gap")
        if not self._locked:
            if t_s < self._t_next_try:
                return False
            self._t_next_try = t_s + _ACQUIRE_EVERY_S  # the batch start-up fit is the costly step
            if self._acquire():
                self._locked = True
                self._rejections = 0
                self._nis = 3.0
                self._make_table()
            return self._locked
        self._advance(t_s)
        self._before_correct()
        nu, H, S = self._ekf.innovation(y, *self._theta_jac())
        d2 = float(nu @ np.linalg.solve(S, nu))
        accepted = True
        if d2 > self.gate:
            self._rejections += 1
            self.n_rejected += 1
            if self._rejections < self.max_rejections:
                accepted = False
            else:  # persistent: the rhythm changed, not an outlier -- re-lock on the phase
                self._relock()
                nu, H, S = self._ekf.innovation(y, *self._theta_jac())
                d2 = float(nu @ np.linalg.solve(S, nu))
        if accepted:
            self._rejections = 0
            self._ekf.correct(nu, H, S, r_scale=max(1.0, d2 / self.gate), phase_only=self._irregular())
        self._nis += 0.1 * (min(d2, 100.0) - self._nis)
        if self._nis > 4.0 * self.gate:
            self._unlock("innovations persistently large")
        else:
            self._make_table()
        return accepted

    def _relock(self):
        om = self._ekf.x[1]
        self._ekf.inflate(0.05**2, (0.1 * om) ** 2)
        self.n_relocks += 1
        self._t_relock = self._ekf.t

    def _irregular(self):
        """True while the rhythm is disturbed: the template is then not learned from the data."""
        # one beat after a re-lock: learn phase and rate, not the template
        return self._ekf.t - self._t_relock < 1.0 / max(self._ekf.x[1], 0.3)

    def _advance(self, t_s):
        self._ekf.propagate(t_s)

    def _before_correct(self):
        """Hook run after the propagation to a measurement, before its EKF correction."""

    def _theta_jac(self):
        """Phase at the EKF's time and its derivatives with respect to x[0], x[1]."""
        return float(self._ekf.x[0]), 1.0, 0.0

    # ---- prediction

    def _evaluate(self, t_s, theta, rate):
        tab = self._tab
        u = (theta - math.floor(theta)) * _TABLE_SIZE
        i = int(u)
        if i >= _TABLE_SIZE:
            i = _TABLE_SIZE - 1
        w = u - i
        a, b = tab[i:i + 2].tolist()
        w0 = 1.0 - w
        r2 = rate * rate
        return _prediction(
            t_s,
            (a[0] * w0 + b[0] * w, a[1] * w0 + b[1] * w, a[2] * w0 + b[2] * w),
            ((a[3] * w0 + b[3] * w) * rate, (a[4] * w0 + b[4] * w) * rate, (a[5] * w0 + b[5] * w) * rate),
            ((a[6] * w0 + b[6] * w) * r2, (a[7] * w0 + b[7] * w) * r2, (a[8] * w0 + b[8] * w) * r2),
            True,
        )

    def _fallback(self, t_s):
        return _prediction(t_s, self._p_last, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False)

    def predict(self, t_s, *, now_s=None) -> Prediction:
        t_s = _time(t_s, "t_s")
        if self._tab is None or t_s - self._tab_t > self.max_gap_s:
            return self._fallback(t_s)
        theta, rate = self._phase_at(t_s, now_s)
        return self._evaluate(t_s, theta, rate)

    def _phase_at(self, t_s, now_s):
        return self._tab_theta + self._tab_omega * (t_s - self._tab_t), self._tab_omega

    @abc.abstractmethod
    def _acquire(self) -> bool:
        """Try to initialise the EKF from the buffered measurements."""


class FourierEKF(_FourierBase):
    """Fourier-series motion model with heart rate, phase and coefficients estimated by an EKF.

    Parameters
    ----------
    n_harmonics : int
        Harmonics per axis (default 10: the mitral motion has content up to
        ~10x the heart rate). Fewer are fitted while the data are too few.
    measurement_noise_mm : float
        Standard deviation (mm) of the tracking noise per axis (default 0.2).
    phase_noise : float
        Phase random-walk intensity (cycles^2/s, default 2e-4).
    rate_noise_hz : float
        Heart-rate random walk (Hz/sqrt(s), default 0.05).
    offset_noise_mm, coef_noise_mm : float
        Random walks (mm/sqrt(s)) of the mean position (default 0.3) and of
        each Fourier coefficient (default 0.05).
    gate : float
        Innovation gate on the squared Mahalanobis distance (3 dof, default
        25, p ~ 1.5e-5 for a consistent filter). A gated measurement is
        dropped; after ``max_rejections`` (default 3) in a row the rhythm is
        taken to have changed: the phase and rate covariances are inflated
        and the measurement used (re-lock).
    max_gap_s : float
        Without measurements for this long (default 1 s), predictions fall
        back to the newest measurement and the model re-acquires.
    acquire_s : float
        Data span (s) the start-up search needs (default 2.5 s); at least
        1.5 periods of the found rate must be in it.
    assumed_horizon_s : float
        Unused here (see :class:`EKGAidedFourier`).

    Notes
    -----
    Start-up: once ``acquire_s`` of measurements are buffered, a batch
    least-squares fit of a 4-harmonic series on a grid of heart rates
    (30-204 bpm) picks the rate, which is refined with the full series; the
    EKF starts from that fit. Until then, and whenever lock is lost
    (measurement gap; running mean of the normalised innovation squared
    above ``4 * gate``), predictions are the newest measurement with
    ``valid=False``.
    """

    name = "fourier-ekf"

    def __init__(self, *, acquire_s=2.5, **kwargs):
        self.acquire_s = _positive(acquire_s, "acquire_s")
        super().__init__(**kwargs)

    def _acquire(self) -> bool:
        if len(self._buf) < 12:
            return False
        t_end = self._buf[-1][0]
        pts = [(t, y) for t, y in self._buf if t >= t_end - max(self.acquire_s, 4.0)]
        t = np.array([p[0] for p in pts])
        if t[-1] - t[0] < self.acquire_s:
            return False
        y = np.array([p[1] for p in pts])
        # A drifting probe moves the whole motion in the robot frame: the rate search and the fit run
        # with and without a linear trend, and the better fit wins (irregular beats give a spurious
        # slope, and taking it out then degrades the fit). A removed trend's value at t_end goes into
        # the mean position, which the EKF then follows as a random walk.
        tt = t - t[-1]
        A = np.column_stack([np.ones_like(tt), tt])
        trend = np.linalg.lstsq(A, y, rcond=None)[0]  # (2, 3): value at t_end, slope
        best = None
        for y_c, offset in ((y, None), (y - A @ trend, trend[0])):
            f = _search_rate(t, y_c, self.n_harmonics, 1.5)
            if f is None:
                continue
            rms = _ls_fit(f * tt, y_c, min(4, self.n_harmonics), self.measurement_noise_mm)[1]
            if best is None or rms < best[0]:
                best = (rms, f, y_c, offset)
        if best is None:
            return False
        _, f, y, offset = best
        return self._init_from_fit(f * tt, y, t[-1], f, offset_mm=offset)

    def _init_from_fit(self, theta, y, t_end, f, offset_mm=None):
        nh = self.n_harmonics
        while nh > 1 and 1.5 * (1 + 2 * nh) > len(theta):
            nh -= 1
        sig = self.measurement_noise_mm
        coef_nh, rms, cov_nh = _ls_fit(theta, y, nh, sig)
        motion_rms = float(np.sqrt(np.mean(np.sum((y - y.mean(0)) ** 2, axis=1) / 3.0)))
        if motion_rms < 3.0 * sig or rms > max(2.0 * sig, 0.25 * motion_rms):
            return False  # no periodic motion to predict, or it does not fit
        p = 1 + 2 * self.n_harmonics
        q = coef_nh.shape[1]
        coef = np.zeros((3, p))
        coef[:, :q] = coef_nh
        if offset_mm is not None:
            coef[:, 0] += offset_mm
        cov = np.diag(np.concatenate(([0.0], (_PRIOR_MM / np.repeat(np.arange(1, self.n_harmonics + 1), 2)) ** 2)))
        cov[:q, :q] = cov_nh
        theta_end = float(theta[-1])
        self._ekf.init(t_end, theta_end, f, coef, 0.01**2, (0.03 * f) ** 2, cov)
        return True


def _systole_s(rr, law, rr_sys=None):
    """Systole (s) of a beat of ``rr`` s after an RR interval of ``rr_sys`` s (default ``rr``).

    ``law = (T60_s, b)``: ``T60_s * (rr_sys / 1 s) ** b``, the power law of the QT/RR relation
    (Bazett: b = 1/2, Fridericia: b = 1/3; its constants differ from one person to the next,
    Malik et al., Heart 2002), which :class:`EKGAidedFourier` learns from the motion;
    restitution: the preceding interval sets the systole. At most ``_SYSTOLE_MAX_FRACTION``
    of the beat, so that every beat keeps a diastole (the warp's second segment).
    """
    t60, b = law
    return min(t60 * (rr if rr_sys is None else rr_sys) ** b, _SYSTOLE_MAX_FRACTION * rr)


def _pchip_slope(m_left, h_left, m_right, h_right):
    """PCHIP derivative at a knot between two rising segments (SciPy's weighted harmonic mean)."""
    w1 = 2.0 * h_right + h_left
    w2 = h_right + 2.0 * h_left
    return (w1 + w2) / (w1 / m_left + w2 / m_right)


def _hermite(x, h, y0, y1, d0, d1):
    """Cubic Hermite on ``[0, h]`` from ``(0, y0)`` slope ``d0`` to ``(h, y1)`` slope ``d1``: value, slope."""
    u = x / h
    u2 = u * u
    u3 = u2 * u
    v = (2 * u3 - 3 * u2 + 1) * y0 + (u3 - 2 * u2 + u) * h * d0 + (3 * u2 - 2 * u3) * y1 + (u3 - u2) * h * d1
    dv = ((6 * u2 - 6 * u) * (y0 - y1)) / h + (3 * u2 - 4 * u + 1) * d0 + (3 * u2 - 2 * u) * d1
    return v, dv


def _largest_phase_gap(w):
    """The widest gap (cycles) between the sample phases ``w`` (cycles, any range) around the unit circle."""
    u = np.unique(np.mod(np.asarray(w, dtype=float), 1.0))
    if u.size == 0:
        return 1.0
    return float(max(np.max(np.diff(u)) if u.size > 1 else 0.0, 1.0 - u[-1] + u[0]))


def _warp_phase(tau, rr, law, ts, prev_diastole_s):
    """Phase and d phase / d tau of the C1 warp of :func:`_warp` at ``0 <= tau < rr`` (scalars)."""
    sigma = law[0]
    td = rr - ts
    m_sys = sigma / ts
    m_dia = (1.0 - sigma) / td
    h_prev = td if prev_diastole_s is None else prev_diastole_s
    ts_next = _systole_s(rr, law)  # the next beat's systole, set by this beat's length
    d_r = _pchip_slope((1.0 - sigma) / h_prev, h_prev, m_sys, ts)
    d_s = _pchip_slope(m_sys, ts, m_dia, td)
    if tau < ts:
        return _hermite(tau, ts, 0.0, sigma, d_r, d_s)
    d_e = _pchip_slope(m_dia, td, sigma / ts_next, ts_next)
    return _hermite(tau - ts, td, sigma, 1.0, d_s, d_e)


def _warp(tau, rr, law, rr_sys=None, prev_diastole_s=None, with_rr=True):
    """Phase within a beat at ``tau`` s after its R-peak, for a beat of ``rr`` s.

    The monotone cubic Hermite (PCHIP) interpolant through phase 0 at the
    R-peak, ``sigma`` at the end of systole and 1 at the next R-peak, for a
    systole law ``law = (T60_s, b)`` (``sigma = T60_s / 1 s``, so phase equals
    time at 60 bpm), continuously differentiable (the phase rate changes
    smoothly, across R-peaks too). Systole lasts ``T60_s * (rr_sys / 1 s) ** b``
    (systole changes far less with the heart rate than diastole), at most
    ``_SYSTOLE_MAX_FRACTION rr`` (:func:`_systole_s`):
    ``rr_sys`` is the RR interval *before* the beat, which sets its systole
    (restitution; default ``rr``); diastole fills the rest of the beat. The
    slopes at the knots are PCHIP's, from the neighbouring segments: the
    previous beat's diastole (``prev_diastole_s`` long, from phase
    ``sigma - 1`` to 0; default: as long as this beat's) and the next beat's
    systole (set by ``rr``). ``law=None``: phase linear in
    time, ``tau / rr``. Capped at ``1 - _HOLD_EPS`` (end-diastole) for an
    overdue beat. Returns ``(phase, d phase/d tau, d phase/d rr)``; the last
    by a central difference (0 unless ``with_rr``: :meth:`Predictor.predict`
    needs none). With ``rr_sys`` given, the end of systole does
    not depend on ``rr`` (unless clamped), and the phase in systole only
    slightly (through the slope at its end).
    """
    tau = max(0.0, tau)
    if law is None:
        w, w_tau, w_rr = tau / rr, 1.0 / rr, -tau / (rr * rr)
    elif tau >= rr:
        return 1.0 - _HOLD_EPS, 0.0, 0.0
    else:
        w, w_tau = _warp_phase(tau, rr, law, _systole_s(rr, law, rr_sys), prev_diastole_s)
        h = 1e-4 * rr
        if with_rr and tau < rr - h:
            wp = _warp_phase(tau, rr + h, law, _systole_s(rr + h, law, rr_sys), prev_diastole_s)[0]
            wm = _warp_phase(tau, rr - h, law, _systole_s(rr - h, law, rr_sys), prev_diastole_s)[0]
            w_rr = (wp - wm) / (2.0 * h)
        else:
            w_rr = 0.0
    if w >= 1.0 - _HOLD_EPS:
        return 1.0 - _HOLD_EPS, 0.0, 0.0
    return w, w_tau, w_rr


def _hermite_array(x, h, y0, y1, d0, d1):
    u = x / h
    u2 = u * u
    u3 = u2 * u
    return ((2 * u3 - 3 * u2 + 1) * y0 + (u3 - 2 * u2 + u) * h * d0
            + (3 * u2 - 2 * u3) * y1 + (u3 - u2) * h * d1)


def _pchip_slope_array(m_left, h_left, m_right, h_right):
    w1 = 2.0 * h_right + h_left
    w2 = h_right + 2.0 * h_left
    return (w1 + w2) / (w1 / m_left + w2 / m_right)


def _warp_array(tau, rr, law, rr_sys=None, prev_diastole_s=None):
    """Vectorised phase of :func:`_warp` only.

    ``tau`` (n,) and ``rr`` (g, 1) -> (g, n), the others scalars; or all of them (n,) arrays
    (one beat per sample), where NaN in ``rr_sys`` / ``prev_diastole_s`` stands for None.
    """
    tau = np.maximum(tau, 0.0)
    if law is None:
        return np.minimum(tau / rr, 1.0 - _HOLD_EPS)
    sigma, b = law
    rr_sys = rr if rr_sys is None else np.where(np.isnan(rr_sys), rr, rr_sys)
    ts = np.minimum(sigma * rr_sys**b, _SYSTOLE_MAX_FRACTION * rr)
    td = rr - ts
    m_sys = sigma / ts
    m_dia = (1.0 - sigma) / td
    h_prev = td if prev_diastole_s is None else np.where(np.isnan(prev_diastole_s), td, prev_diastole_s)
    ts_next = np.minimum(sigma * rr**b, _SYSTOLE_MAX_FRACTION * rr)
    d_r = _pchip_slope_array((1.0 - sigma) / h_prev, h_prev, m_sys, ts)
    d_s = _pchip_slope_array(m_sys, ts, m_dia, td)
    d_e = _pchip_slope_array(m_dia, td, sigma / ts_next, ts_next)
    w = np.where(tau < ts, _hermite_array(np.minimum(tau, ts), ts, 0.0, sigma, d_r, d_s),
                 _hermite_array(np.clip(tau - ts, 0.0, td), td, sigma, 1.0, d_s, d_e))
    w = np.where(tau >= rr, 1.0, w)
    return np.minimum(w, 1.0 - _HOLD_EPS)


_RR_GRID = np.exp(np.linspace(math.log(0.45), math.log(1.8), 81))  # relative beat lengths searched


class EKGAidedFourier(_FourierBase):
    """Fourier-series motion model phase-locked to the EKG's R-peaks.

    The motion is modelled as a function of the time since the last R-peak
    and of the length of the beat: phase ``k + W(t - r_k; RR_k) + delta`` in
    beat ``k`` (R-peak at ``r_k``), with ``W`` the warp of :func:`_warp` and
    the Fourier series of :class:`FourierEKF` in that phase. ``W`` is a C1
    monotone cubic through phase 0 at the R-peak, ``sigma`` at the end of
    systole and 1 at the next R-peak, with a systole ``T60 * RR_{k-1} ** b``
    set by the RR interval *before* the beat, ``RR_{k-1}`` (restitution: the duration of
    systole follows the preceding interval, observed at the R-peak, not the
    beat's own length, which only the next R-peak decides), and a diastole
    filling the rest of the beat. So the systole of every beat is known
    when it starts (a premature beat: the short systole of its coupling
    interval; the beat after a compensatory pause: the long one of the
    pause), and only the diastole depends on ``RR_k``. The EKF state is
    ``[delta, RR_k, coefficients]``: at each R-peak ``delta`` is reset to 0
    (a premature beat simply starts the next cycle early) and ``RR_k`` to
    its prior, the median of the last five RR intervals (robust to a
    premature beat and its compensatory pause) with a standard deviation
    from their spread (at least 2 %, and the R-peak jitter) -- for a beat
    started by a premature R-peak, its compensatory pause (below); within
    the beat the measurements of the diastole refine ``RR_k`` -- a beat
    shorter or longer than its prior shows in an early or late E wave. A
    beat longer than ``RR_k`` waits at end-diastole instead of predicting a
    contraction that has not been triggered; the next contraction is
    anticipated only while the expected R-peak is not yet overdue at
    ``now_s``. What no causal model can know is the early R-peak that will
    cut the current beat short: the simulator compresses that coupling
    beat's whole diastole into the time left, which shows only once its
    E wave comes early.

    The systole law ``(T60, b)`` is learned from the motion and the EKG, not
    assumed: the power law of the QT/RR relation, whose constants are
    individual (Malik et al., "Relation between QT and RR intervals is highly
    individual among healthy subjects", Heart 2002) and of the same form for
    electromechanical systole. When the template is fitted at start-up, and
    again every ``relearn_s`` seconds, a coordinate search over ``T60`` and
    ``b`` (steps of 8 % and 0.25, ``b`` in [0, 1]) keeps the law whose warp
    lets the Fourier series fit the completed beats' samples with the lowest
    residual, by more than 3 % (below that the law is not identifiable: at a
    steady rate only ``T60 * RR ** b`` shows, and the law stays); the template
    is then refitted in the new phase. ``systole_s_at_60bpm`` and
    ``systole_exponent`` are the start (the textbook 0.35 s, and Bazett's
    1/2); ``learn_warp=False`` keeps them.

    Premature beats. An R-peak that comes earlier than ``premature_fraction``
    of the running median RR after the previous one is taken as premature
    (an extrasystole), and the beat it starts as one that ends with a
    compensatory pause: its RR prior is ``2 RR_med - coupling`` (the full
    compensatory pause of a ventricular extrasystole, the premature beat
    and its pause spanning two sinus intervals) instead of ``RR_med``, with
    a standard deviation of at least 10 % of it, so that an incomplete pause
    (an atrial extrasystole resets the sinus node) is still found by the
    measurements. Without it the premature beat is modelled as a sinus beat
    of the median RR: its systole (set by the coupling interval) is right,
    but its E wave is predicted ~55 ms (90 bpm) to ~80 ms (60 bpm) early and
    its diastole too short by the time the R-peak came early;
    ``compensatory_pause=False`` restores that model.

    Causal: only R-peaks already observed (and measurements) are used.
    R-peaks arrive in real time, measurements ~60 ms late; an R-peak newer
    than the newest measurement phase-locks predictions at once and enters
    the EKF when the measurements catch up.

    Parameters
    ----------
    systole_s_at_60bpm : float or None
        Duration of systole (s) after a 1 s RR interval, the start of the
        learned law (default 0.35 s, the textbook electromechanical
        systole); None for a phase linear in the time since the R-peak
        (nothing learned).
    systole_exponent : float
        ``b`` of the start law (default 0.5, Bazett's), in [0, 1].
    learn_warp : bool
        Learn the systole law from the motion (default True; see above).
    relearn_s : float
        Search the law again this often (s of measurements; default 5).
    r_peak_jitter_s : float
        Standard deviation (s) of the R-peak detection time (default 0.005).
    rr_noise_s : float
        Random walk (s/sqrt(s)) of the current beat's RR within the beat
        (default 0.01; a beat's length is one number, decided by its next
        R-peak: the walk only keeps the estimate adaptable).
    overdue_tolerance_s : float
        An R-peak is overdue this long (s) after its expected time (default
        0.03).
    premature_fraction : float
        An R-peak less than this fraction of the running median RR after
        the previous one is premature (default 0.75: an extrasystole with
        the usual coupling of 0.5-0.7 RR is caught, while a sinus rhythm
        with 10 % beat-to-beat variability crosses it about once in 80
        beats -- 0.8 would be once in 30 -- where the measurements then have
        to correct a 25 % too long prior).
    compensatory_pause : bool
        Give a premature beat the RR prior of a full compensatory pause
        (default True; see above).
    assumed_horizon_s : float
        ``now_s`` when :meth:`predict` is not given it is
        ``t_s - assumed_horizon_s`` (default 0.1 s). Pass ``now_s`` for the
        best handling of late beats.
    **kwargs
        As for :class:`FourierEKF` (``n_harmonics``, noises, ``gate``, ...;
        ``phase_noise`` is the random walk of ``delta``).

    Notes
    -----
    Start-up: after two R-peaks and measurements covering the cycle with no
    gap wider than an eighth (a fixed grid of sixteenths left a regular rhythm
    commensurate with the volume rate, 120 bpm at 25 volumes/s, samples on
    25 fixed phases 0.05 apart in diastole, with one sixteenth empty for ever;
    and at least 1.5 samples per coefficient), a Bayesian
    least-squares fit at the R-peak phases starts the EKF. It uses the
    samples of completed beats (at their actual RR) and the current beat's
    systole, not its diastole (its length is only a prior). The first
    observed beat's systole follows an interval not seen (taken to be its
    own RR); a template fitted with it is provisional and is replaced by a
    fit without it as soon as the samples allow (after the third R-peak): a
    template fitted to misplaced samples is slow to unlearn, the EKF
    absorbing its phase error in ``delta`` beat after beat. Without R-peaks
    it never locks (use :class:`FourierEKF`).
    """

    name = "ekg-fourier"

    def __init__(self, *, systole_s_at_60bpm=0.35, systole_exponent=0.5, learn_warp=True, relearn_s=5.0,
                 r_peak_jitter_s=0.005, rr_noise_s=0.01, overdue_tolerance_s=0.03, premature_fraction=0.75,
                 compensatory_pause=True, **kwargs):
        if systole_s_at_60bpm is not None:
            systole_s_at_60bpm = _positive(systole_s_at_60bpm, "systole_s_at_60bpm")
            if systole_s_at_60bpm >= 0.8:
                raise ValueError(f"systole_s_at_60bpm must be < 0.8 s, got {systole_s_at_60bpm}")
        self.systole_s_at_60bpm = systole_s_at_60bpm
        self.systole_exponent = float(systole_exponent)
        if not 0.0 <= self.systole_exponent <= 1.0:
            raise ValueError(f"systole_exponent must be in [0, 1], got {systole_exponent}")
        if not isinstance(learn_warp, bool):
            raise TypeError(f"learn_warp must be a bool, got {type(learn_warp).__name__}")
        self.learn_warp = learn_warp
        self.relearn_s = _positive(relearn_s, "relearn_s")
        self.r_peak_jitter_s = _positive(r_peak_jitter_s, "r_peak_jitter_s")
        self.rr_noise_s = _positive(rr_noise_s, "rr_noise_s", allow_zero=True)
        self.overdue_tolerance_s = _positive(overdue_tolerance_s, "overdue_tolerance_s", allow_zero=True)
        self.premature_fraction = _positive(premature_fraction, "premature_fraction")
        if self.premature_fraction >= 1.0:
            raise ValueError(f"premature_fraction must be in (0, 1), got {premature_fraction}")
        if not isinstance(compensatory_pause, bool):
            raise TypeError(f"compensatory_pause must be a bool, got {type(compensatory_pause).__name__}")
        self.compensatory_pause = compensatory_pause
        super().__init__(**kwargs)

    def reset(self) -> None:
        super().reset()
        self._ekf.q[1] = self.rr_noise_s**2
        self._peaks = deque(maxlen=12)  # observed R-peak times
        self._n_peaks = 0  # R-peaks observed in all; the k-th (0-based) has phase k
        self._rr = math.nan  # running median RR (s): the prior RR of a sinus beat
        self._rr_sd = math.nan
        self._priors = deque(maxlen=12)  # (RR prior, its sd) of the beat each observed R-peak starts
        self._shapes = deque(maxlen=12)  # (RR before, previous diastole) of each R-peak's beat: its warp
        self.n_premature = 0  # R-peaks taken as premature
        self._beat_rr = math.nan  # RR prior of the beat the EKF is in, and its sd
        self._beat_rr_sd = math.nan
        self._beat_shape = (None, None)  # its warp: RR before it (sets the systole), previous diastole (s)
        self._beat = -1  # index of the beat the EKF is in
        self._r_beat = math.nan  # its R-peak time
        self._provisional = False  # template fitted with the first observed beat's guessed systole
        self._t_refit = math.inf
        self._law = None if self.systole_s_at_60bpm is None else (self.systole_s_at_60bpm, self.systole_exponent)
        self._t_relearn = math.inf
        self.n_law_changes = 0

    @property
    def systole_law(self):
        """The systole law in use, ``(T60_s, b)``: systole ``T60_s * (RR before / 1 s) ** b`` (None: linear phase)."""
        return self._law

    # ---- R-peaks

    def observe_r_peak(self, t_s) -> bool:
        t_s = _time(t_s, "t_s")
        if self._peaks and t_s < self._peaks[-1] + _REFRACTORY_S:
            return False
        prev_rr = self._rr
        self._peaks.append(t_s)
        self._n_peaks += 1
        if len(self._peaks) >= 2:
            rr = np.diff(np.array(self._peaks))
            med = float(np.median(rr[-5:]))
            recent = rr[-8:]
            recent = recent[np.abs(recent - med) <= 0.25 * med]  # sinus intervals only
            spread = 1.4826 * float(np.median(np.abs(recent - np.median(recent)))) / med if len(recent) else 0.0
            self._rr = med
            # at least 2 % (and the R-peak jitter of an interval): the measurements refine it in diastole only
            self._rr_sd = max(med * min(max(spread, 0.02), 0.3), math.sqrt(2.0) * self.r_peak_jitter_s)
        prior = (self._rr, self._rr_sd)
        coupling = t_s - self._peaks[-2] if len(self._peaks) >= 2 else math.nan
        if math.isfinite(prev_rr) and coupling < self.premature_fraction * prev_rr:
            self.n_premature += 1
            if self.compensatory_pause:  # the premature beat and its pause span two sinus intervals
                pause = 2.0 * prev_rr - coupling
                prior = (pause, max(self._rr_sd, 0.1 * pause))
        self._priors.append(prior)
        self._shapes.append(self._shape_after(coupling))
        return True

    def _shape_after(self, rr_before):
        """Warp shape ``(rr_sys, prev_diastole_s)`` of the beat of an R-peak ``rr_before`` s after the last."""
        if not math.isfinite(rr_before):
            return (None, None)
        if self._law is None:
            return (rr_before, None)
        prev_rr_sys = self._shapes[-1][0] if self._shapes else None
        return (rr_before, rr_before - _systole_s(rr_before, self._law, prev_rr_sys))

    def _prior(self, k):
        """RR prior and its sd of the beat R-peak ``k`` (global index) starts."""
        first = self._n_peaks - len(self._peaks)
        j = k - first
        return self._priors[j] if 0 <= j < len(self._priors) else (self._rr, self._rr_sd)

    def _shape(self, k):
        """Warp shape of the beat R-peak ``k`` (global index) starts: (RR before it, previous diastole)."""
        first = self._n_peaks - len(self._peaks)
        j = k - first
        return self._shapes[j] if 0 <= j < len(self._shapes) else (None, None)

    def _pending(self, t_from, t_to):
        """Observed R-peaks (global index, time) after beat ``self._beat`` with t_from < r <= t_to."""
        first = self._n_peaks - len(self._peaks)
        return [(first + j, r) for j, r in enumerate(self._peaks)
                if t_from < r <= t_to and first + j > self._beat]

    # ---- EKF with R-peak events

    def _advance(self, t_s):
        ekf = self._ekf
        for k, r in self._pending(ekf.t, t_s):
            ekf.propagate(r, integrate=False)
            self._apply_peak(k, r)
        ekf.propagate(t_s, integrate=False)
        ekf.x[1] = max(ekf.x[1], 0.2)

    def _apply_peak(self, k, r):
        ekf = self._ekf
        self._beat_rr, self._beat_rr_sd = self._prior(k)
        self._beat_shape = self._shape(k)
        ekf.x[0] = 0.0
        ekf.x[1] = self._beat_rr
        for i in (0, 1):
            ekf.P[i, :] = 0.0
            ekf.P[:, i] = 0.0
        ekf.P[0, 0] = (self.r_peak_jitter_s / self._rr) ** 2
        ekf.P[1, 1] = self._beat_rr_sd**2
        self._beat = k
        self._r_beat = r

    def _check_beat_length(self):
        """Robust search of the current beat's length over a grid; resets the EKF's RR if far better.

        The EKF refines RR only locally; a beat much shorter than expected
        (the one a premature R-peak will end) or longer (a compensatory
        pause) shows as a systolic upstroke or an E wave well off the
        predicted time. The cost is the clipped squared normalised residual
        of the measurements since the R-peak (robust to tracking outliers)
        plus a clipped Gaussian prior on RR.
        """
        ekf = self._ekf
        r0 = self._r_beat
        pts = [(t, y) for t, y in self._buf if t > r0]
        if len(pts) < 3:
            return
        nu, _, S = ekf.innovation(pts[-1][1], *self._theta_jac())
        if float(nu @ np.linalg.solve(S, nu)) < 4.0:
            return  # the EKF is not surprised: no search
        tau = np.array([p[0] for p in pts]) - r0
        y = np.array([p[1] for p in pts])
        rr_now = float(ekf.x[1])
        cand = np.concatenate(([rr_now], self._rr * _RR_GRID))[:, None]
        theta = _warp_array(tau, cand, self._law, *self._beat_shape)
        theta[0] += float(ekf.x[0])
        model = _design(self._beat + theta, self.n_harmonics) @ ekf.coef.T  # (g, n, 3)
        r2 = np.sum((model - y) ** 2, axis=2) / self.measurement_noise_mm**2
        z2 = ((cand[:, 0] - self._beat_rr) / self._beat_rr_sd) ** 2
        cost = np.sum(np.minimum(r2, 25.0), axis=1) + np.minimum(z2, 16.0)
        best = int(np.argmin(cost))
        if best and cost[0] - cost[best] > 16.0:
            ekf.x[0] = 0.0
            ekf.x[1] = float(cand[best, 0])
            for i in (0, 1):
                ekf.P[i, :] = 0.0
                ekf.P[:, i] = 0.0
            ekf.P[0, 0] = (self.r_peak_jitter_s / self._rr) ** 2
            ekf.P[1, 1] = (0.02 * ekf.x[1]) ** 2
            self.n_relocks += 1

    def _theta_jac(self):
        ekf = self._ekf
        w, _, w_rr = _warp(ekf.t - self._r_beat, float(ekf.x[1]), self._law, *self._beat_shape)
        theta = w + float(ekf.x[0])
        if theta >= 1.0 - _HOLD_EPS:
            return self._beat + 1.0 - _HOLD_EPS, 0.0, 0.0
        return self._beat + theta, 1.0, w_rr

    def _before_correct(self):
        self._refit()
        self._relearn()
        self._check_beat_length()

    def _irregular(self):
        # a beat much shorter or longer than the sinus RR (premature beat, compensatory pause)
        return abs(self._ekf.x[1] - self._rr) > max(0.15 * self._rr, 2.0 * self._rr_sd)

    def _relock(self):
        # the phase is pinned by R-peaks: loosen the beat's length and offset
        self._ekf.inflate(0.02**2, (0.2 * self._ekf.x[1]) ** 2)
        self.n_relocks += 1

    def _make_table(self):
        super()._make_table()
        self._tab_beat = self._beat
        self._tab_r = self._r_beat
        self._tab_shape = self._beat_shape

    def _template_fit(self, strict):
        """Bayesian LS fit of the template to the buffered samples at their R-peak phases, or None.

        Only samples whose phase is known are used: completed beats (their
        actual RR), and the current one (its length only a prior) only in
        its systole, whose duration the RR before it sets. ``strict``: not
        the beats whose preceding RR was not observed either (the first
        observed beat: its systole, taken to follow its own RR, may be off
        by the beat-to-beat variability). A template fitted to misplaced
        samples is slow to unlearn: the EKF absorbs its phase error in
        ``delta``, beat after beat. Returns ``(coef, cov, t, j, rr)``: ``j``
        the index into ``self._peaks`` of each sample's beat, ``rr`` the
        beats' lengths (the last one a prior).
        """
        peaks = np.array(self._peaks)
        t = np.array([p[0] for p in self._buf])
        y = np.array([p[1] for p in self._buf])
        keep = t >= peaks[0]
        t, y = t[keep], y[keep]
        j = np.searchsorted(peaks, t, side="right") - 1
        rr = np.append(np.diff(peaks), self._priors[-1][0])
        shapes = list(self._shapes)  # the RR before each beat sets its systole
        law = self._law
        last = len(peaks) - 1
        if law is None:
            keep = j < last
        else:
            keep = (j < last) | (t - peaks[last] < _systole_s(rr[last], law, shapes[last][0]))
            if strict:
                keep &= np.array([sh[0] is not None for sh in shapes])[j]
        t, y, j = t[keep], y[keep], j[keep]
        p = 1 + 2 * self.n_harmonics
        if len(t) < 1.5 * p:
            return None
        w = np.array([_warp(ti - peaks[ji], rr[ji], law, *shapes[ji], with_rr=False)[0]
                      for ti, ji in zip(t, j)])
        if _largest_phase_gap(w) > 1.0 / 8.0:
            return None
        first = self._n_peaks - len(self._peaks)
        sig = self.measurement_noise_mm
        coef, rms, cov = _ls_fit(first + j + w, y, self.n_harmonics, sig)
        motion_rms = float(np.sqrt(np.mean(np.sum((y - y.mean(0)) ** 2, axis=1) / 3.0)))
        if motion_rms < 3.0 * sig or rms > max(2.0 * sig, 0.25 * motion_rms):
            return None
        return coef, cov, t, j, rr

    # ---- learning the systole law

    def _completed_beats(self):
        """The buffered samples of completed beats whose preceding RR was observed, for the law search.

        Returns ``(tau, rr, rr_before, rr_before_prev, y, beat)`` (n,) arrays (NaN: not observed;
        ``y`` (n, 3), ``beat`` the global beat index), or None with too few samples.
        """
        if len(self._peaks) < 3:
            return None
        peaks = np.array(self._peaks)
        t = np.array([p[0] for p in self._buf])
        y = np.array([p[1] for p in self._buf])
        j = np.searchsorted(peaks, t, side="right") - 1
        rb = np.array([np.nan if sh[0] is None else sh[0] for sh in self._shapes])
        rbp = np.concatenate(([np.nan], rb[:-1]))
        keep = (j >= 0) & (j < len(peaks) - 1)
        keep[keep] &= np.isfinite(rb[j[keep]])
        if np.count_nonzero(keep) < 3 * (1 + 2 * self.n_harmonics):
            return None
        t, y, j = t[keep], y[keep], j[keep]
        first = self._n_peaks - len(self._peaks)
        return t - peaks[j], np.diff(peaks)[j], rb[j], rbp[j], y, first + j

    def _law_rms(self, law, tau, rr, rb, rbp, y, beat):
        """Residual RMS (mm) of the template's Bayesian LS fit to the samples, in the warp of ``law``."""
        t60, b = law
        prev_dia = rb - np.minimum(t60 * np.where(np.isnan(rbp), rb, rbp) ** b, _SYSTOLE_MAX_FRACTION * rb)
        w = _warp_array(tau, rr, law, rb, prev_dia)
        return _ls_fit(beat + w, y, self.n_harmonics, self.measurement_noise_mm)[1]

    def _learn_law(self, max_steps) -> bool:
        """Coordinate search of the systole law (see the class docstring); True where it changed."""
        if not self.learn_warp or self._law is None:
            return False
        data = self._completed_beats()
        if data is None:
            return False
        best, best_rms = self._law, self._law_rms(self._law, *data)
        for _ in range(max_steps):
            t60, b = best
            cands = [(t60 / _LAW_T60_STEP, b), (t60 * _LAW_T60_STEP, b), (t60, b - _LAW_B_STEP), (t60, b + _LAW_B_STEP)]
            cands = [(t, e) for t, e in cands if _LAW_T60_RANGE_S[0] <= t <= _LAW_T60_RANGE_S[1] and 0.0 <= e <= 1.0]
            rms = [self._law_rms(c, *data) for c in cands]
            i = int(np.argmin(rms))
            if rms[i] >= (1.0 - _LAW_MIN_GAIN) * best_rms:
                break
            best, best_rms = cands[i], rms[i]
        if best == self._law:
            return False
        self._law = best
        rbs = [sh[0] for sh in self._shapes]
        self._shapes = deque(maxlen=self._shapes.maxlen)
        for rb in rbs:  # the previous diastole of each beat follows the law too
            self._shapes.append(self._shape_after(math.nan if rb is None else rb))
        j = self._beat - (self._n_peaks - len(self._peaks))
        if 0 <= j < len(self._shapes):
            self._beat_shape = self._shapes[j]
        self.n_law_changes += 1
        return True

    def _relearn(self):
        """Every ``relearn_s``: search the law again; refit the template in its phase where it changed."""
        ekf = self._ekf
        if ekf.t < self._t_relearn:
            return
        self._t_relearn = ekf.t + self.relearn_s
        if not self._learn_law(max_steps=2):
            return
        fit = self._template_fit(strict=True)
        if fit is None:
            return
        ekf.x[0] = 0.0  # the beat's phase offset was relative to the old warp
        self._replace_template(fit[0], fit[1])

    def _acquire(self) -> bool:
        if len(self._peaks) < 2 or not math.isfinite(self._rr):
            return False
        self._learn_law(max_steps=8)
        fit = self._template_fit(strict=True)
        self._provisional = fit is None
        if fit is None:
            fit = self._template_fit(strict=False)
            if fit is None:
                return False
        coef, cov, t, j, rr = fit
        first = self._n_peaks - len(self._peaks)
        jl = int(j[-1])
        self._beat_rr, self._beat_rr_sd = self._prior(first + jl)
        self._beat_shape = self._shapes[jl]
        self._ekf.init(float(t[-1]), 0.0, float(rr[jl]), coef,
                       (self.r_peak_jitter_s / self._rr) ** 2, self._rr_sd**2, cov)
        self._beat = first + jl
        self._r_beat = float(self._peaks[jl])
        self._t_refit = float(t[-1]) + _ACQUIRE_EVERY_S
        self._t_relearn = float(t[-1]) + self.relearn_s
        return True

    def _refit(self):
        """Replace a provisional template (the first beat's systole guessed) once a strict fit is possible."""
        ekf = self._ekf
        if not self._provisional or ekf.t < self._t_refit:
            return
        self._t_refit = ekf.t + _ACQUIRE_EVERY_S
        fit = self._template_fit(strict=True)
        if fit is None:
            return
        self._replace_template(fit[0], fit[1])
        self._provisional = False

    def _replace_template(self, coef, cov):
        """Put a template fit (``coef`` (3, p), per-axis covariance ``cov`` (p, p)) into the EKF's state,
        uncorrelated with its phase and RR."""
        ekf = self._ekf
        ekf.x[2:] = coef.reshape(-1)
        ekf.P[2:, :] = 0.0
        ekf.P[:, 2:] = 0.0
        for d in range(3):
            sl = slice(2 + d * ekf.p, 2 + (d + 1) * ekf.p)
            ekf.P[sl, sl] = cov

    # ---- prediction

    def _phase_at(self, t_s, now_s):
        law = self._law
        k_new = self._n_peaks - 1
        if k_new > self._tab_beat and t_s >= self._peaks[-1]:
            # an R-peak newer than the EKF's beat: phase-lock to it now
            k, r, delta, rr = k_new, self._peaks[-1], 0.0, self._priors[-1][0]
            shape = self._shapes[-1]
        else:
            k, r, delta, rr = self._tab_beat, self._tab_r, self._tab_theta, self._tab_omega
            shape = self._tab_shape
        tau = t_s - r
        if tau < rr:
            w, w_tau, _ = _warp(tau, rr, law, *shape, with_rr=False)
            theta = w + delta
            if theta >= 1.0 - _HOLD_EPS:
                return k + 1.0 - _HOLD_EPS, 0.0
            return k + theta, w_tau
        # past the expected end of the beat: its R-peak has not been observed
        r_expected = r + rr
        now = t_s - self.assumed_horizon_s if now_s is None else now_s
        if now <= r_expected + self.overdue_tolerance_s:
            # anticipate the contraction; its systole follows this beat's (expected) length
            prev_dia = None if law is None else rr - _systole_s(rr, law, shape[0])
            w, w_tau, _ = _warp(t_s - r_expected, self._rr, law, rr, prev_dia, with_rr=False)
            return k + 1.0 + w, w_tau
        return k + 1.0 - _HOLD_EPS, 0.0  # overdue: wait at end-diastole


def make_predictor(name: str, **kwargs) -> Predictor:
    """Build a predictor by name.

    Parameters
    ----------
    name : {"none", "fourier-ekf", "ekg-fourier"}
        See :data:`PREDICTORS`.
    **kwargs
        Keyword options of the predictor's class.

    Returns
    -------
    Predictor
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, got {type(name).__name__}")
    classes = {"none": NoPrediction, "fourier-ekf": FourierEKF, "ekg-fourier": EKGAidedFourier}
    if name not in classes:
        raise ValueError(f"name must be one of {PREDICTORS}, got {name!r}")
    return classes[name](**kwargs)
