"""Cardiac rhythm: R-peak times, cardiac phase, a synthetic EKG, and the
phase-driven state of the left ventricle (wall contraction, leaflet opening).

The rhythm is the clock of every cardiac motion model in :mod:`echoguide.sim`.
A :class:`CardiacRhythm` holds a sequence of R-peak times and maps any time
inside that sequence to

* a beat index ``k`` (``r_peaks_s[k] <= t < r_peaks_s[k + 1]``),
* a cardiac phase in ``[0, 1)`` (0 at each R-peak), and
* an unwrapped phase ``k + phase`` that is continuous and strictly
  increasing in time.

Time warp
---------
Heart-rate changes mostly shorten or lengthen diastole; systole lasts about
the same time. The rhythm therefore does not map time in a beat to phase
linearly. A systole that follows an RR interval of length ``RR`` (s) lasts

    T_sys(RR) = 0.35 s * sqrt(RR / 1 s)            (Bazett-like scaling)

(:func:`systole_duration_s`: 0.35 s at 60 bpm, 0.25 s at 120 bpm, 0.61 s at
20 bpm) and occupies phase ``[0, SYSTOLE_PHASE) = [0, 0.35)``; diastole
fills the rest of the beat and phase ``[0.35, 1)``.

Which RR sets a beat's systole. The duration of systole (the QT interval,
electromechanical systole, ejection) follows the *preceding* RR interval
(electrical restitution: the action potential of a beat is shaped by the
recovery time the previous interval gave it), not the beat's own length,
which is not decided until the next R-peak. So beat ``k`` (R-peak ``r_k``
to ``r_{k+1}``, length ``RR_k = r_{k+1} - r_k``) has the systole

    S_k = min(T_sys(RR_{k-1}), SYSTOLE_MAX_FRACTION * RR_k)       (k >= 1)

and beat 0, which has no predecessor here, ``min(T_sys(RR_0), 0.8 RR_0)``.
This is what a ventricular extrasystole does: it interrupts the diastole of
the beat before it (the *coupling* beat, whose systole was a normal one,
set by the sinus interval before it), and the premature beat itself has the
short systole of its short coupling interval; the beat after a
compensatory pause, the longer systole of the pause. It also keeps the
warp causal at every R-peak: the systole of a beat is known when the beat
starts (:class:`echoguide.robot.predict.EKGAidedFourier` models the same
rule), and only the diastole stretches or shrinks with the beat's length.
The clamp to ``SYSTOLE_MAX_FRACTION = 0.8`` of the beat keeps a diastole
when a very short beat follows a long one (a premature beat at a high
rate: at 200 bpm the coupling interval of a premature beat is 0.195 s,
barely longer than the 0.19 s systole of the sinus beat it cuts short).

The unwrapped phase is the monotone piecewise-cubic Hermite interpolant
(PCHIP) through the knots

    (r_k, k)  and  (r_k + S_k, k + 0.35)   for every beat k,

so the phase is exactly 0 at every R-peak and exactly 0.35 at every end of
systole, strictly increasing (the knots are, in time and in phase:
``0 < S_k <= 0.8 RR_k``), and continuously differentiable in time, also
across R-peaks where the RR interval changes (a motion model driven by it has
a continuous velocity). At a steady rate a beat's own RR and the one
before it are the same, and at a steady 60 bpm all knot segments have
slope 1 and the warp is the identity: ``phase = (t - r_0) mod 1``. The
warp is a simulator's clock, not a causal beat detector: it still needs
the next R-peak for the length of the diastole. A premature R-peak
compresses the whole diastole of the coupling beat (E wave, diastasis and
A wave) into the time left after its normal systole, so that diastole
runs early and fast from its start: at 60 bpm a 0.65 s coupling beat
leaves 0.30 s for it instead of 0.65 s; a 0.46 s coupling interval right
after a 1.35 s compensatory pause (clamped systole) only 0.09 s. (A real
extrasystole truncates diastole rather than compressing it; a phase
template cannot.)

Rhythm generation
-----------------
:meth:`CardiacRhythm.generate` draws sinus RR intervals
``60/bpm * (1 + variability * N(0, 1))`` clipped to
``[RR_MIN_S, RR_MAX_S] = [0.3, 3.0] s`` (the interval range of the accepted
20..200 bpm), independently per beat. With a premature-beat rate ``p`` a beat
comes early: its coupling interval is ``PREMATURE_COUPLING = 0.65`` of the
sinus interval it replaces, and the following interval is lengthened by the
time it was early (a full compensatory pause), so the pair spans exactly the
two sinus intervals it replaces (two nominal RR without variability). The
beat that ends a compensatory pause is never itself premature; to make the
long-run fraction of premature beats equal ``p``, each other beat is
premature with probability ``p / (1 - p)``. ``p = 0.5`` gives bigeminy.
Sinus intervals and premature-beat draws come from two independent streams
spawned from the seed, so a longer rhythm extends a shorter one with the
same seed.

Phase functions
---------------
:func:`contraction` and :func:`leaflet_opening` are smooth (C2), periodic
functions of phase with values in ``[0, 1]``, built from quintic
"smootherstep" segments between knots (flat at every knot).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import PchipInterpolator

__all__ = [
    "BPM_RANGE",
    "RR_MIN_S",
    "RR_MAX_S",
    "SYSTOLE_PHASE",
    "SYSTOLE_S_AT_60BPM",
    "SYSTOLE_MAX_FRACTION",
    "PREMATURE_COUPLING",
    "CardiacRhythm",
    "systole_duration_s",
    "contraction",
    "leaflet_opening",
]

BPM_RANGE = (20.0, 200.0)
"""Accepted nominal heart rates (inclusive), beats per minute."""

RR_MIN_S = 60.0 / BPM_RANGE[1]
"""Shortest sinus RR interval (s) a generated rhythm draws (0.3 s)."""

RR_MAX_S = 60.0 / BPM_RANGE[0]
"""Longest sinus RR interval (s) a generated rhythm draws (3.0 s)."""

SYSTOLE_PHASE = 0.35
"""Phase at the end of systole: systole is phase [0, 0.35)."""

SYSTOLE_S_AT_60BPM = 0.35
"""Duration of systole (s) after a 1 s RR interval; scales like sqrt(RR)."""

SYSTOLE_MAX_FRACTION = 0.8
"""Upper bound of a beat's systole, as a fraction of the beat's own length."""

PREMATURE_COUPLING = 0.65
"""Coupling interval of a premature beat, as a fraction of the sinus RR."""

_VARIABILITY_MAX = 1.0
_PREMATURE_RATE_MAX = 0.5

# Synthetic PQRST: one Gaussian per wave, in the style of McSharry's ECGSYN
# but written directly in time. Columns: centre relative to the R-peak (s),
# width sigma (s), amplitude (mV), and whether centre and width scale with
# the beat's systole / 0.35 s, i.e. sqrt(preceding RR / 1 s) (QT-like,
# Bazett). Q and S are mirror images so their slopes cancel at the R-peak
# and the R-peak time is exactly the waveform's maximum.
_EKG_WAVES = (
    # name  centre_s  sigma_s  amp_mv  scales
    ("P", -0.160, 0.025, 0.15, False),
    ("Q", -0.022, 0.007, -0.15, False),
    ("R", 0.000, 0.009, 1.00, False),
    ("S", 0.022, 0.007, -0.15, False),
    ("T", 0.270, 0.050, 0.30, True),
)

# Knots (phase, value) of the phase functions; smootherstep in between.
_CONTRACTION_KNOTS = (
    (0.00, 0.00),  # R-peak, end-diastole
    (0.04, 0.00),  # isovolumic contraction
    (0.35, 1.00),  # ejection -> end-systole
    (0.39, 1.00),  # isovolumic relaxation
    (0.55, 0.25),  # rapid filling (E)
    (0.80, 0.20),  # diastasis
    (0.96, 0.00),  # atrial kick (A)
    (1.00, 0.00),
)
_LEAFLET_KNOTS = (
    (0.00, 0.00),  # closed through systole
    (0.39, 0.00),  # mitral opening at end of isovolumic relaxation
    (0.46, 1.00),  # E wave: wide open
    (0.62, 0.15),  # diastasis: nearly closed
    (0.76, 0.15),
    (0.87, 0.70),  # A wave: atrial kick reopens
    (0.97, 0.00),  # closure before the next R-peak
    (1.00, 0.00),
)


# --------------------------------------------------------------------------
# input validation


def _real_scalar(value, name, *, lo=-math.inf, hi=math.inf, lo_open=False):
    """Return ``value`` as a finite float in the range, else raise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    too_low = value <= lo if lo_open else value < lo
    if not math.isfinite(value) or too_low or value > hi:
        bracket = "(" if lo_open else "["
        raise ValueError(f"{name} must be finite and in {bracket}{lo}, {hi}], got {value}")
    return value


def _real_array(values, name):
    """Return ``values`` as a finite float64 array (any shape), else raise."""
    try:
        arr = np.asarray(values)
    except (TypeError, ValueError) as exc:  # e.g. ragged nested sequences
        raise TypeError(f"{name} must be a real number or array of real numbers") from exc
    if arr.dtype.kind not in "iuf":
        raise TypeError(
            f"{name} must be a real number or array of real numbers, got dtype {arr.dtype}"
        )
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def _phase_array(phase):
    """Validate a phase array and wrap it into [0, 1)."""
    return np.mod(_real_array(phase, "phase"), 1.0)


def _child_generators(seed, n):
    """``n`` independent generators derived from an int seed or a Generator."""
    if isinstance(seed, np.random.Generator):
        return seed.spawn(n)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(
            f"seed must be a non-negative int or numpy.random.Generator, got {type(seed).__name__}"
        )
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(n)]


# --------------------------------------------------------------------------
# rhythm generation


def systole_duration_s(rr_s, law=None):
    """Duration of systole (s) after an RR interval of ``rr_s`` (s).

    ``0.35 s * sqrt(rr_s / 1 s)``: 0.35 s at 60 bpm. In a
    :class:`CardiacRhythm` ``rr_s`` is the interval *preceding* the beat
    (restitution), and the result is clamped to 0.8 of the beat's own length
    (see the module docstring and :attr:`CardiacRhythm.systole_durations_s`).
    Vectorised; shape of ``rr_s``. ``law``: ``(T60_s, exponent)`` for another law
    ``T60_s * (rr_s / 1 s) ** exponent`` (default ``(0.35, 0.5)``; exponent 0: a fixed systole).
    """
    if law is None:
        return SYSTOLE_S_AT_60BPM * np.sqrt(np.asarray(rr_s, dtype=np.float64))
    t60, ex = law
    return float(t60) * np.power(np.asarray(rr_s, dtype=np.float64), float(ex))


def _beat_systoles_s(r_peaks_s, law=None):
    """Systole (s) of every beat: ``T_sys`` of the preceding RR (beat 0: its own), <= 0.8 RR.

    Shape ``(len(r_peaks_s) - 1,)``.
    """
    rr_s = np.diff(r_peaks_s)
    preceding_rr_s = np.concatenate((rr_s[:1], rr_s[:-1]))
    return np.minimum(systole_duration_s(preceding_rr_s, law), SYSTOLE_MAX_FRACTION * rr_s)


def _sinus_rr_s(rng, n, rr_nominal_s, variability):
    """``n`` i.i.d. sinus RR intervals (s), clipped to [RR_MIN_S, RR_MAX_S]."""
    z = rng.standard_normal(n)
    return np.clip(rr_nominal_s * (1.0 + variability * z), RR_MIN_S, RR_MAX_S)


def _premature_intervals(rng, n, rate):
    """Boolean (n,): interval i is the short coupling interval of a premature beat.

    Candidates are drawn with probability ``rate / (1 - rate)``; in a run of
    consecutive candidates every other one is kept (the interval after a
    coupling interval is its compensatory pause), which makes the long-run
    fraction of premature beats ``rate``. The last interval is never a
    coupling interval (it would have no pause).
    """
    u = rng.random(n)
    if rate <= 0.0:
        return np.zeros(n, dtype=bool)
    candidate = u < rate / (1.0 - rate)
    idx = np.arange(n)
    run_start = np.maximum.accumulate(np.where(candidate & ~np.r_[False, candidate[:-1]], idx, 0))
    coupling = candidate & ((idx - run_start) % 2 == 0)
    coupling[-1] = False
    return coupling


def _apply_premature(sinus_rr_s, coupling):
    """RR intervals with premature beats and full compensatory pauses."""
    rr = sinus_rr_s.copy()
    i = np.flatnonzero(coupling)
    early_s = (1.0 - PREMATURE_COUPLING) * sinus_rr_s[i]
    rr[i] -= early_s
    rr[i + 1] += early_s
    return rr


def _covering_prefix(r_peaks_s, premature, end_s):
    """Trim to the first R-peak at or after ``end_s`` (not ending on a premature beat)."""
    last = int(np.searchsorted(r_peaks_s, end_s, side="left"))
    if last < len(r_peaks_s) - 1 and premature[last]:
        last += 1
    if last >= len(r_peaks_s):
        raise RuntimeError("internal error: generated rhythm too short")  # pragma: no cover
    return r_peaks_s[: last + 1], premature[: last + 1]


def _unwrapped_phase_interpolant(r_peaks_s, law=None):
    """PCHIP through (r_k, k) and (r_k + S_k, k + SYSTOLE_PHASE), S_k from :func:`_beat_systoles_s`."""
    n = len(r_peaks_s) - 1
    knots_t = np.empty(2 * n + 1)
    knots_phase = np.empty(2 * n + 1)
    knots_t[0::2] = r_peaks_s
    knots_t[1::2] = r_peaks_s[:-1] + _beat_systoles_s(r_peaks_s, law)
    knots_phase[0::2] = np.arange(n + 1)
    knots_phase[1::2] = np.arange(n) + SYSTOLE_PHASE
    return PchipInterpolator(knots_t, knots_phase, extrapolate=False)


def _readonly(arr):
    arr = np.array(arr, copy=True)
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------
# the rhythm


@dataclass(frozen=True, eq=False, repr=False)
class CardiacRhythm:
    """A sequence of heart beats: R-peak times, phase, heart rate and EKG.

    Usually made by :meth:`generate`; can also wrap measured R-peak times.
    The rhythm is defined on ``[start_s, end_s)``, from the first to the last
    R-peak; querying a time outside raises ``ValueError``. See the module
    docstring for the time warp from time to phase.

    Systole follows the preceding RR interval. The systole of beat ``k``
    (:attr:`systole_durations_s`) is ``T_sys(RR_{k-1})`` (beat 0: its own
    RR), at most 0.8 of the beat: as in the heart, where the duration of
    systole (QT, ejection) is set by the recovery time the previous interval
    gave (restitution), while the beat's own length, unknown until the next
    R-peak, only sets its diastole. A premature R-peak therefore interrupts
    the diastole of the beat before it and leaves that beat's systole
    normal; the premature beat has the short systole of its coupling
    interval, the beat after a compensatory pause the longer systole of the
    pause. Everything about a beat's systole is known at its R-peak.

    Parameters
    ----------
    r_peaks_s : array_like, shape (n,)
        Strictly increasing R-peak times (s), ``n >= 2``. Every RR interval
        must be longer than 0.1225 s (``SYSTOLE_S_AT_60BPM ** 2``, the
        interval as long as the systole ``systole_duration_s`` gives it;
        ~490 bpm, far beyond any heart).
    premature : array_like of bool, shape (n,), optional
        True where an R-peak is a premature beat. Default all False.
    bpm : float, optional
        Nominal heart rate. Default: ``60 / mean(RR)``.
    systole_law : (T60_s, exponent), optional
        Another systole law, ``T60_s * (RR / 1 s) ** exponent`` (exponent 0: a fixed
        systole), for evaluating predictors on a motion law they were not written for.
        Default None: :func:`systole_duration_s`'s ``0.35 s * sqrt(RR)``.

    Notes
    -----
    Instances are immutable (their arrays are read-only) and compare by
    identity; compare ``r_peaks_s`` to compare rhythms.
    """

    r_peaks_s: np.ndarray
    premature: np.ndarray | None = None
    bpm: float | None = None
    systole_law: tuple | None = None
    _phase_pchip: PchipInterpolator = field(init=False, repr=False)

    def __post_init__(self):
        r = _real_array(self.r_peaks_s, "r_peaks_s")
        if r.ndim != 1 or r.size < 2:
            raise ValueError(f"r_peaks_s must have shape (n,) with n >= 2, got shape {r.shape}")
        rr = np.diff(r)
        law = None
        if self.systole_law is not None:
            t60, ex = (float(v) for v in self.systole_law)
            if not (0.05 <= t60 <= 0.6 and 0.0 <= ex <= 1.0):
                raise ValueError(f"systole_law must be (T60 in [0.05, 0.6] s, exponent in [0, 1]), "
                                 f"got {self.systole_law!r}")
            law = (t60, ex)
            object.__setattr__(self, "systole_law", law)
        if np.any(rr <= systole_duration_s(np.maximum(rr, 0.0), law)):
            raise ValueError(
                "r_peaks_s must be strictly increasing with every RR interval longer "
                f"than the systole it would set (> {SYSTOLE_S_AT_60BPM**2:.4f} s)"
            )
        if self.premature is None:
            premature = np.zeros(r.shape, dtype=bool)
        else:
            premature = np.asarray(self.premature)
            if premature.shape != r.shape or premature.dtype != bool:
                raise ValueError(
                    f"premature must be a bool array of shape {r.shape}, "
                    f"got {premature.dtype} {premature.shape}"
                )
        bpm = 60.0 / float(np.mean(rr)) if self.bpm is None else _real_scalar(
            self.bpm, "bpm", lo=0.0, lo_open=True
        )
        object.__setattr__(self, "r_peaks_s", _readonly(r))
        object.__setattr__(self, "premature", _readonly(premature))
        object.__setattr__(self, "bpm", bpm)
        object.__setattr__(self, "_phase_pchip", _unwrapped_phase_interpolant(r, law))

    def __repr__(self):
        return (
            f"CardiacRhythm(n_beats={self.n_beats}, start_s={self.start_s:g}, "
            f"end_s={self.end_s:g}, bpm={self.bpm:g}, n_premature={int(self.premature.sum())})"
        )

    # ---- construction

    @classmethod
    def generate(
        cls,
        duration_s,
        *,
        bpm=60.0,
        variability=0.0,
        premature_beat_rate=0.0,
        seed=0,
        t0_s=0.0,
        systole_law=None,
    ):
        """Draw a random rhythm covering ``[t0_s - RR, t0_s + duration_s + RR]``.

        ``RR = 60 / bpm``. The first R-peak is at exactly ``t0_s - RR``; with
        ``variability == 0`` and no premature beats R-peaks fall at
        ``t0_s + k * RR``. For a fixed seed, a longer ``duration_s`` extends the
        same sequence of beats.

        Parameters
        ----------
        duration_s : float
            Length of the interval of interest (s), ``>= 0``.
        bpm : float
            Nominal heart rate, in ``[20, 200]``.
        variability : float
            Relative standard deviation of the sinus RR intervals, in
            ``[0, 1]`` (0.1 gives RR sd of about 10 %).
        premature_beat_rate : float
            Long-run fraction of beats that are premature, in ``[0, 0.5]``.
        seed : int or numpy.random.Generator
            Seed of the draws; the same seed gives the same rhythm.
        t0_s : float
            Start of the interval of interest (s).

        Returns
        -------
        CardiacRhythm
        """
        duration_s = _real_scalar(duration_s, "duration_s", lo=0.0)
        bpm = _real_scalar(bpm, "bpm", lo=BPM_RANGE[0], hi=BPM_RANGE[1])
        variability = _real_scalar(variability, "variability", lo=0.0, hi=_VARIABILITY_MAX)
        rate = _real_scalar(
            premature_beat_rate, "premature_beat_rate", lo=0.0, hi=_PREMATURE_RATE_MAX
        )
        t0_s = _real_scalar(t0_s, "t0_s")
        rng_rr, rng_premature = _child_generators(seed, 2)

        rr_nominal_s = 60.0 / bpm
        start_s = t0_s - rr_nominal_s
        end_s = t0_s + duration_s + rr_nominal_s
        # every interval pair spans >= 2 * RR_MIN_S, so this many always covers
        n = int(math.ceil((end_s - start_s) / RR_MIN_S)) + 4
        coupling = _premature_intervals(rng_premature, n, rate)
        rr_s = _apply_premature(_sinus_rr_s(rng_rr, n, rr_nominal_s, variability), coupling)
        r_peaks_s = start_s + np.concatenate(([0.0], np.cumsum(rr_s)))
        premature = np.concatenate(([False], coupling))
        r_peaks_s, premature = _covering_prefix(r_peaks_s, premature, end_s)
        return cls(r_peaks_s, premature=premature, bpm=bpm, systole_law=systole_law)

    # ---- properties

    @property
    def n_beats(self):
        """Number of complete beats (RR intervals), ``len(r_peaks_s) - 1``."""
        return len(self.r_peaks_s) - 1

    @property
    def start_s(self):
        """First R-peak (s): start of the defined time range."""
        return float(self.r_peaks_s[0])

    @property
    def end_s(self):
        """Last R-peak (s): end (exclusive) of the defined time range."""
        return float(self.r_peaks_s[-1])

    @property
    def rr_intervals_s(self):
        """RR intervals (s), shape (n_beats,): ``diff(r_peaks_s)``."""
        return np.diff(self.r_peaks_s)

    @property
    def systole_durations_s(self):
        """Duration of each beat's systole (s), shape (n_beats,).

        Beat ``k``: ``min(systole_duration_s(RR_{k-1}), 0.8 * RR_k)``, the
        preceding RR interval setting it (beat 0: its own RR).
        """
        return _beat_systoles_s(self.r_peaks_s, self.systole_law)

    # ---- time -> beat

    def _times(self, t_s, name="t_s"):
        t = _real_array(t_s, name)
        if np.any(t < self.start_s) or np.any(t >= self.end_s):
            raise ValueError(
                f"{name} must lie in [{self.start_s:g}, {self.end_s:g}) s, the range "
                "covered by this rhythm's R-peaks (generate a longer rhythm)"
            )
        return t

    def _beat_index(self, t):
        return np.searchsorted(self.r_peaks_s, t, side="right") - 1

    def beat_index(self, t_s):
        """Index ``k`` of the beat containing ``t_s``: ``r_peaks_s[k] <= t < r_peaks_s[k+1]``.

        Parameters
        ----------
        t_s : float or array_like, any shape
            Times (s) in ``[start_s, end_s)``.

        Returns
        -------
        numpy.intp or ndarray of intp, shape of ``t_s``
        """
        return self._beat_index(self._times(t_s))[()]

    def rr_s(self, t_s):
        """Length (s) of the RR interval containing ``t_s``; shape of ``t_s``."""
        t = self._times(t_s)
        return np.diff(self.r_peaks_s)[self._beat_index(t)][()]

    def heart_rate_bpm(self, t_s):
        """Instantaneous heart rate ``60 / rr_s(t_s)`` (bpm); shape of ``t_s``."""
        return 60.0 / self.rr_s(t_s)

    def r_peaks_between(self, t0_s, t1_s):
        """R-peak times ``r`` with ``t0_s <= r < t1_s``, shape (m,)."""
        t0_s = _real_scalar(t0_s, "t0_s")
        t1_s = _real_scalar(t1_s, "t1_s", lo=t0_s)
        lo, hi = np.searchsorted(self.r_peaks_s, [t0_s, t1_s], side="left")
        return self.r_peaks_s[lo:hi].copy()

    # ---- time -> phase

    def unwrapped_phase(self, t_s):
        """Cumulative cardiac phase ``beat_index + phase`` (cycles), shape of ``t_s``.

        Continuous, strictly increasing and continuously differentiable in
        time; ``r_peaks_s[k]`` maps to exactly ``k``.
        """
        t = self._times(t_s)
        k = self._beat_index(t)
        return (k + self._wrapped_phase(t, k))[()]

    def _wrapped_phase(self, t, k):
        # exact 0 at R-peaks; guard [0, 1) against rounding near the next peak
        phase = np.where(t == self.r_peaks_s[k], 0.0, self._phase_pchip(t) - k)
        return np.clip(phase, 0.0, np.nextafter(1.0, 0.0))

    def phase(self, t_s):
        """Cardiac phase in ``[0, 1)``: 0 at R-peaks, ``SYSTOLE_PHASE`` at end of systole.

        Parameters
        ----------
        t_s : float or array_like, any shape
            Times (s) in ``[start_s, end_s)``.

        Returns
        -------
        float or ndarray, shape of ``t_s``
        """
        t = self._times(t_s)
        return self._wrapped_phase(t, self._beat_index(t))[()]

    def phase_rate_per_s(self, t_s):
        """Time derivative of the phase (cycles/s), shape of ``t_s``; > 0, continuous."""
        return self._phase_pchip.derivative(1)(self._times(t_s))[()]

    def phase_accel_per_s2(self, t_s):
        """Second time derivative of the phase (cycles/s^2), shape of ``t_s``.

        Piecewise linear in time (the warp is piecewise cubic); it jumps at the
        knots of the warp and is 0 everywhere at a steady 60 bpm.
        """
        return self._phase_pchip.derivative(2)(self._times(t_s))[()]

    def systole_end_s(self, beat):
        """End-of-systole time(s) (s) of beat index/indices ``beat``, where phase is 0.35.

        ``r_peaks_s[k] + systole_durations_s[k]``: the systole of beat ``k`` is
        set by the RR interval before it (beat 0: its own), at most 0.8 of
        the beat.
        """
        k = np.asarray(beat)
        if not np.issubdtype(k.dtype, np.integer):
            raise TypeError("beat must be an integer or array of integers")
        if np.any(k < 0) or np.any(k >= self.n_beats):
            raise ValueError(f"beat must be in [0, {self.n_beats - 1}]")
        return (self.r_peaks_s[k] + _beat_systoles_s(self.r_peaks_s, self.systole_law)[k])[()]

    # ---- EKG

    def ekg_mv(self, t_s):
        """Synthetic lead-II-like EKG (mV), shape of ``t_s``.

        A sum of five Gaussians (P, Q, R, S, T) per beat; the R wave has
        amplitude 1 mV and its maximum lies exactly at each R-peak time. The
        T wave's delay and width scale with the beat's systole
        (:attr:`systole_durations_s` / 0.35 s, i.e. ``sqrt`` of the preceding
        RR interval unless clamped): the QT interval follows the preceding RR
        and shortens at high heart rates. No noise or baseline wander.

        Parameters
        ----------
        t_s : float or array_like, any shape
            Times (s) in ``[start_s, end_s)``.

        Returns
        -------
        float or ndarray, shape of ``t_s``
        """
        t = self._times(t_s)
        k = self._beat_index(t)
        rr = np.diff(self.r_peaks_s)
        # QT stretch of each R-peak's beat; the last R-peak's beat: the RR before it
        stretch_of_peak = np.append(_beat_systoles_s(self.r_peaks_s, self.systole_law) / SYSTOLE_S_AT_60BPM,
                                    np.sqrt(rr[-1]))
        n_peaks = len(self.r_peaks_s)
        out = np.zeros_like(t)
        for offset in (-1, 0, 1, 2):
            j = k + offset
            valid = (j >= 0) & (j < n_peaks)
            j = np.clip(j, 0, n_peaks - 1)
            dt = t - self.r_peaks_s[j]
            out += np.where(valid, _pqrst_mv(dt, stretch_of_peak[j]), 0.0)
        return out[()]


def _pqrst_mv(dt_s, stretch):
    """One beat's PQRST (mV) at times ``dt_s`` after its R-peak."""
    out = np.zeros(np.shape(dt_s))
    for _, centre_s, sigma_s, amp_mv, scales in _EKG_WAVES:
        s = stretch if scales else 1.0
        out += amp_mv * np.exp(-0.5 * ((dt_s - centre_s * s) / (sigma_s * s)) ** 2)
    return out


# --------------------------------------------------------------------------
# phase functions


def _smootherstep(x):
    """Quintic 6x^5 - 15x^4 + 10x^3 on [0, 1]: 0 -> 1, zero 1st and 2nd derivative at the ends."""
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _smooth_piecewise(phase, knots):
    """Smootherstep interpolation through (phase, value) knots on [0, 1]."""
    x = np.array([k[0] for k in knots])
    v = np.array([k[1] for k in knots])
    i = np.clip(np.searchsorted(x, phase, side="right") - 1, 0, len(x) - 2)
    u = (phase - x[i]) / (x[i + 1] - x[i])
    return v[i] + (v[i + 1] - v[i]) * _smootherstep(u)


def contraction(phase):
    """Ventricular contraction state: 0 at end-diastole, 1 at end-systole.

    Fraction of the stroke volume ejected, for a simulator to shrink the
    myocardial walls: 0 at the R-peak, isovolumic until phase 0.04, ejection
    to 1 at end-systole (phase 0.35), isovolumic relaxation, rapid filling
    (E) down to 0.25 by phase 0.55, diastasis (0.20 at 0.80), atrial kick (A)
    back to 0 by phase 0.96. Smooth (C2) and periodic.

    Parameters
    ----------
    phase : float or array_like, any shape
        Cardiac phase; wrapped into [0, 1) (period 1).

    Returns
    -------
    float or ndarray, shape of ``phase``, values in [0, 1]
    """
    return _smooth_piecewise(_phase_array(phase), _CONTRACTION_KNOTS)[()]


def leaflet_opening(phase):
    """Mitral leaflet opening: 0 closed, 1 fully open.

    Closed through systole and isovolumic relaxation (until phase 0.39), wide
    open at the E wave (phase 0.46), nearly closed (0.15) at diastasis
    (0.62-0.76), reopened to 0.7 by the atrial kick (A, phase 0.87), closed
    again at phase 0.97. Smooth (C2) and periodic.

    Parameters
    ----------
    phase : float or array_like, any shape
        Cardiac phase; wrapped into [0, 1) (period 1).

    Returns
    -------
    float or ndarray, shape of ``phase``, values in [0, 1]
    """
    return _smooth_piecewise(_phase_array(phase), _LEAFLET_KNOTS)[()]
