"""Model-based feed-forward for the wrist servo: inverse dynamics on the predicted trajectory (issue 18 item 2).

The thesis' loop (Eq. 4.16) is a PD controller on the newest target: the
robot follows the target through its own closed-loop dynamics (on the
Phantom, -3 dB at 7 Hz with a 3.5 dB peak), so the sharp systolic corners of
the mitral motion come out late and overshot whatever the prediction. When
the predictor also says where the target will be, how fast and with what
acceleration, the force that makes the arm follow that trajectory exactly
can be computed from a model of the arm and applied ahead of the error; the
PD loop then corrects only the residual. This is the *feed-forward
computed-torque* scheme of An, Atkeson & Hollerbach (*Model-Based Control of
a Robot Manipulator*, MIT Press 1988, ch. 6) and Craig (*Introduction to
Robotics*, 3rd ed. 2005, section 10.8 "feedforward nonlinear control"): per
wrist axis, with the desired trajectory ``x_d, v_d, a_d`` (mm, mm/s, mm/s^2)

    F = m_hat a_d / 1000 + b_hat v_d + kp (x_d - x) + kd (v_d - v)

(``m_hat`` in kg, ``b_hat`` in N/(mm/s)). With an exact model the tracking
error obeys ``m e'' + (b + kd) e' + kp e = 0`` and decays whatever the
trajectory; a model error leaves a residual that the PD loop (the thesis'
gains, unchanged) corrects as before, so it degrades toward the thesis'
behaviour, not into instability: the feedback loop is the same.

The model is the robot's own, measured, never the simulator's:
:class:`PlantIdentifier` estimates per axis ``m a + b v = F`` online from the
forces the controller commanded and the encoder positions, by least squares
on *filtered regressors* (both sides of the equation pass through the same
second-order low-pass ``L(s) = w^2 / (s + w)^2``, whose state gives
``s L x`` and ``s^2 L x`` without differencing the quantised encoder twice;
Ljung, *System Identification*, 2nd ed. 1999, section 7.6; Slotine & Li,
*Applied Nonlinear Control* 1991, section 8.7). Until an axis has seen
enough excitation (its regressors' information above a threshold) its
feed-forward stays off and the controller is the thesis' PD.
:func:`identify_plant` runs the same estimator over a recorded response.

:class:`FeedForwardController` is the :class:`~echoguide.robot.control.PDController`
with that term added in tracking mode only: the hold, the watchdog, the
workspace clamp, the speed brake and the force limit (applied to the total)
are the PD controller's, unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide.robot.control import PDController, TargetCommand

__all__ = ["FEEDFORWARD_LEAD_S", "PlantModel", "PlantIdentifier", "identify_plant", "FeedForwardController"]

FEEDFORWARD_LEAD_S = 0.0
"""How far past "now" the servo asks the predictor when the feed-forward is on (s). With the model the
arm follows the commanded trajectory without the PD loop's lag, so the trajectory is asked for now: a
lead would make the PD term servo the arm ahead of the target by ``v * lead``. On the noise-free test
plant (tests/robot/test_feedforward.py) a lead of 0 / 0.5 / 1 ms gives 0.015 / 0.048 / 0.081 mm max."""


@dataclass(frozen=True)
class PlantModel:
    """A per-axis point-mass model of the wrist, ``m a + b v = F`` (robot frame axes).

    ``mass_kg`` (3,); ``damping_N_per_mm_s`` (3,) in N/(mm/s); ``valid`` (3,) bool: the axis'
    estimate is backed by enough excitation; ``information`` (3,): the smallest eigenvalue of the
    axis' normalised regressor information (what ``valid`` thresholds).
    """

    mass_kg: np.ndarray
    damping_N_per_mm_s: np.ndarray
    valid: np.ndarray
    information: np.ndarray

    def force_N(self, velocity_mm_s, acceleration_mm_s2) -> np.ndarray:
        """The model's force (3,) for a wrist velocity and acceleration; zero on axes not valid."""
        v = np.asarray(velocity_mm_s, dtype=float).reshape(3)
        a = np.asarray(acceleration_mm_s2, dtype=float).reshape(3)
        f = self.mass_kg * a / 1000.0 + self.damping_N_per_mm_s * v
        return np.where(self.valid, f, 0.0)


class PlantIdentifier:
    """Online least squares for ``m a + b v = F`` per axis from commanded force and encoder position.

    Parameters
    ----------
    filter_hz : corner of the regressor filter ``L(s) = w^2 / (s + w)^2`` (default 4 Hz). Lower
        corners weigh the slow motion, where the damping shows, more: on a 0.3 kg, 3 N s/m test plant
        under the thesis' PD the damping came out 2.7 / 11 / 49 % low at 4 / 8 / 16 Hz (mass within
        0.4 / 0.2 / 2 %), a bias that grows with frequency like a sub-sample timing mismatch between
        the held force and the sampled position would.
    forgetting_s : time constant of exponential forgetting (s); None: none (a fixed plant).
    min_information : an axis is valid once the smallest eigenvalue of its normalised information
        matrix (per second of data) exceeds this; see :meth:`model`.
    mass_range_kg : estimates outside it are not valid (a physical plausibility bound).
    force_delay_steps : samples between a commanded force and the encoder reading it first moves
        (1: the force commanded at step k acts over [k, k+1], seen at k+1).
    """

    def __init__(self, *, filter_hz: float = 4.0, forgetting_s: float | None = 20.0,
                 min_information: float = 1e-3, mass_range_kg=(0.01, 20.0), force_delay_steps: int = 1) -> None:
        if not (math.isfinite(filter_hz) and filter_hz > 0):
            raise ValueError(f"filter_hz must be positive, got {filter_hz}")
        if forgetting_s is not None and not (math.isfinite(forgetting_s) and forgetting_s > 0):
            raise ValueError(f"forgetting_s must be positive or None, got {forgetting_s}")
        lo, hi = (float(x) for x in mass_range_kg)
        if not (0 < lo < hi):
            raise ValueError(f"mass_range_kg must be 0 < lo < hi, got {mass_range_kg}")
        if int(force_delay_steps) < 0:
            raise ValueError("force_delay_steps must be >= 0")
        self.w = 2.0 * math.pi * float(filter_hz)
        self.forgetting_s = None if forgetting_s is None else float(forgetting_s)
        self.min_information = float(min_information)
        self.mass_range_kg = (lo, hi)
        self.force_delay_steps = int(force_delay_steps)
        self.reset()

    def reset(self) -> None:
        self._t = None
        self._x = None  # previous reading, per axis (Python floats: this runs in the 1 kHz control step)
        self._zx = None  # per axis [z1, z2]: the two first-order stages on x
        self._zf = None  # the same on F
        self._forces: list = []
        self._A = [[0.0, 0.0, 0.0] for _ in range(3)]  # per axis: phi_a^2, phi_a phi_v, phi_v^2
        self._B = [[0.0, 0.0] for _ in range(3)]
        self._time_s = 0.0

    def update(self, t_s: float, wrist_mm, force_N) -> None:
        """One sample: the encoder position at ``t_s`` and the force commanded at ``t_s`` (robot frame).

        Over each interval the force is the one commanded ``force_delay_steps`` samples before (held)
        and the position the mean of the interval's two readings; both pass through the same two
        first-order stages ``w / (s + w)`` (exact discretisation), whose states give
        ``s L x = w (z1 - z2)`` and ``s^2 L x = w^2 (x - 2 z1 + z2)`` (``x`` the newest reading).
        """
        x = [float(v) for v in np.asarray(wrist_mm, dtype=float).reshape(3)]
        f_now = [float(v) for v in np.asarray(force_N, dtype=float).reshape(3)]
        if not (all(map(math.isfinite, x)) and all(map(math.isfinite, f_now)) and math.isfinite(t_s)):
            return
        self._forces.append(f_now)
        if self._t is None:
            self._t, self._x = float(t_s), x
            self._zx = [[xi, xi] for xi in x]
            self._zf = [[0.0, 0.0] for _ in range(3)]
            return
        f = self._forces.pop(0) if len(self._forces) > self.force_delay_steps else [0.0, 0.0, 0.0]
        dt = float(t_s) - self._t
        if not (dt > 0):
            self._forces.pop()
            return
        x_prev = self._x
        self._t, self._x = float(t_s), x
        w = self.w
        g = 1.0 - math.exp(-w * dt)
        self._time_s += dt
        learn = self._time_s >= 10.0 / w  # the filters' start-up transient (initial conditions) is not data
        decay = 1.0 if self.forgetting_s is None else math.exp(-dt / self.forgetting_s)
        for i in range(3):
            zx, zf = self._zx[i], self._zf[i]
            u = 0.5 * (x_prev[i] + x[i])
            zx[0] += g * (u - zx[0])
            zx[1] += g * (zx[0] - zx[1])
            zf[0] += g * (f[i] - zf[0])
            zf[1] += g * (zf[0] - zf[1])
            if not learn:
                continue
            pa = w * w * (x[i] - 2.0 * zx[0] + zx[1]) / 1000.0  # s^2 L x in m/s^2 (x kg -> N)
            pv = w * (zx[0] - zx[1])  # s L x in mm/s (x N/(mm/s) -> N)
            A, B = self._A[i], self._B[i]
            A[0] = decay * A[0] + dt * pa * pa
            A[1] = decay * A[1] + dt * pa * pv
            A[2] = decay * A[2] + dt * pv * pv
            B[0] = decay * B[0] + dt * pa * zf[1]
            B[1] = decay * B[1] + dt * pv * zf[1]

    def model(self) -> PlantModel:
        """The current estimate. An axis is valid when its information is enough and its mass plausible.

        The information is the smallest eigenvalue of the axis' information matrix after scaling
        each regressor to unit RMS, divided by the data's duration: a well-conditioned estimate
        (both acceleration and velocity excited, not collinear) gives values near 0.1-1.
        """
        m = np.full(3, math.nan)
        b = np.full(3, math.nan)
        info = np.zeros(3)
        ok = np.zeros(3, dtype=bool)
        for i in range(3):
            a = self._A[i]
            A, B = np.array([[a[0], a[1]], [a[1], a[2]]]), np.array(self._B[i])
            d = np.sqrt(np.diag(A))
            if not np.all(d > 0):
                continue
            An = A / np.outer(d, d)
            trace = float(np.trace(A))
            info[i] = float(np.linalg.eigvalsh(An)[0]) * min(1.0, trace / (trace + 1e-12))
            try:
                m[i], b[i] = np.linalg.solve(A, B)
            except np.linalg.LinAlgError:
                continue
            ok[i] = (info[i] > self.min_information and self.mass_range_kg[0] <= m[i] <= self.mass_range_kg[1]
                     and b[i] > -1e-3 and self._time_s > 1.0)
        return PlantModel(np.where(ok, m, 0.0), np.where(ok, np.maximum(b, 0.0), 0.0), ok, info)


def identify_plant(t_s, wrist_mm, force_N, **kwargs) -> PlantModel:
    """Estimate the plant from a recorded response (the online estimator run over it, no forgetting).

    Parameters
    ----------
    t_s : (n,) sample times (s), increasing.
    wrist_mm : (n, 3) encoder positions (robot frame, mm) at ``t_s``.
    force_N : (n, 3) the force commanded at each ``t_s`` (held until the next sample).
    **kwargs : :class:`PlantIdentifier` options.
    """
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(wrist_mm, dtype=float)
    f = np.asarray(force_N, dtype=float)
    if t.ndim != 1 or x.shape != (t.size, 3) or f.shape != (t.size, 3):
        raise ValueError("t_s must be (n,), wrist_mm and force_N (n, 3)")
    kwargs.setdefault("forgetting_s", None)
    ident = PlantIdentifier(**kwargs)
    for k in range(t.size):
        ident.update(float(t[k]), x[k], f[k])
    return ident.model()


class FeedForwardController(PDController):
    """:class:`~echoguide.robot.control.PDController` plus the identified model's inverse dynamics.

    In tracking mode, when the target carries a velocity and an acceleration
    (the predictor's, mapped to the wrist), the force gains
    ``m_hat a_d / 1000 + b_hat v_d`` on each axis whose model is valid (see
    the module docstring). The identification runs on every step from the
    force this controller commanded and the encoder position, so it is the
    robot's own response. All limits and the watchdog are the PD
    controller's; the force limit applies to the sum.

    Parameters
    ----------
    identifier : PlantIdentifier, optional (default settings)
    model : PlantModel, optional
        A fixed model instead of the online estimate (e.g. from a start-up
        excitation through :func:`identify_plant`); the identifier then does not run.
    **kwargs : :class:`~echoguide.robot.control.PDController` options.
    """

    def __init__(self, *, identifier: PlantIdentifier | None = None, model: PlantModel | None = None,
                 **kwargs) -> None:
        super().__init__(**kwargs)
        self.identifier = None if model is not None else (identifier if identifier is not None else PlantIdentifier())
        self._fixed = model
        self._model = model
        self._steps = 0

    @property
    def model(self) -> PlantModel | None:
        """The model in use (None before the first estimate)."""
        return self._model

    def force(self, t_s: float, wrist_mm, velocity_mm_s, target: TargetCommand | None):
        out = super().force(t_s, wrist_mm, velocity_mm_s, target)
        if self.identifier is not None:
            self.identifier.update(t_s, wrist_mm, out.force_N)
            self._steps += 1
            if self._steps % 50 == 0:  # 20 Hz refresh of the 2x2 solves
                self._model = self.identifier.model()
        return out

    def _feedforward_N(self, target: TargetCommand) -> np.ndarray | None:
        if self._model is None or target.velocity_mm_s is None or target.acceleration_mm_s2 is None:
            return None
        return self._model.force_N(target.velocity_mm_s, target.acceleration_mm_s2)
