"""Real-time health of the live loop: does it keep up with what the run needs?

The live demo (``echoguide demo``) checks, once a second over the last few
seconds, the counters its loop already exposes
(:meth:`echoguide.pipeline.RealtimeServo.metrics`,
:meth:`echoguide.pipeline.RealtimeTracking.metrics`):

* **volume rate**: volumes handed to the trackers per second, against the
  source's rate (the simulated scanner's nominal rate, or the rate at which
  an OpenIGTLink sender's volumes arrived);
* **tracking rate**: volumes the trackers took (the rest were skipped
  because a tracker was still busy), against the volume rate;
* **control loop**: the fraction of the 1 kHz control steps that started
  late;
* **robot watchdog**: the simulated robot's command watchdog braked it
  (the control loop fell silent for 25 periods).

Every decision here is a pure function of :class:`LoopSample` counters;
:class:`HealthMonitor` keeps the recent samples and says when the run
becomes degraded or recovers. Nothing here reads a clock, prints or
touches a thread.

The limits (:class:`HealthLimits`) are stated policies, not fitted to any
run: a volume rate under 80 % of the source's means more than one volume in
five missing, so the pose the controller acts on is regularly one period
(40 ms at 25 Hz) older than the 60 ms the servo's timing and predictor lead
are designed for; a control loop that misses more than 1 % of its steps (begins
them a whole period or more late) spends over 10 ms a second behind its
schedule, several times the occasional 15-35 ms gaps a 2-core machine shows a
few times a minute. (A step begun a few microseconds late, as the sleep's
granularity makes ~5 % of them on a 2-core VM, is not a missed step.)
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass

__all__ = ["LoopSample", "HealthLimits", "Health", "assess", "HealthMonitor"]


@dataclass(frozen=True)
class LoopSample:
    """The live loop's counters at one instant, each cumulative since the loop started.

    Attributes
    ----------
    t_s : float
        When the counters were read (seconds, any monotonic clock).
    volumes : int
        Volumes handed to the trackers (the metrics' ``frames``).
    skipped : int
        Volumes the busier tracker skipped because it was still working on an
        older one (the most of the metrics' ``dropped_volumes``).
    arrived : int or None
        Volumes that reached echoguide from an outside sender, whether or not
        they were handed on; None for the built-in simulator (paced at the
        nominal rate).
    control_overruns : int or None
        Control steps missed: begun a whole period or more late (the metrics' ``control_missed_steps``;
        None: no control loop).
    watchdog_trips : int or None
        How often the robot's command watchdog braked it (None: no such robot).
    """

    t_s: float
    volumes: int
    skipped: int = 0
    arrived: int | None = None
    control_overruns: int | None = None
    watchdog_trips: int | None = None

    @classmethod
    def from_metrics(cls, t_s: float, metrics: Mapping, *, arrived: int | None = None) -> LoopSample:
        """A sample from a live loop's ``metrics()`` dict (``frames``, ``dropped_volumes``, ...)."""
        dropped = metrics.get("dropped_volumes") or {}
        if isinstance(dropped, Mapping):
            skipped = max((int(v) for v in dropped.values()), default=0)
        else:
            skipped = int(dropped)
        # the live servo loop's missed steps (a whole period late); an older loop's overruns otherwise
        overruns = metrics.get("control_missed_steps", metrics.get("control_overruns"))
        trips = metrics.get("robot_watchdog_trips")
        return cls(float(t_s), int(metrics.get("frames") or 0), skipped,
                   None if arrived is None else int(arrived),
                   None if overruns is None else int(overruns), None if trips is None else int(trips))


@dataclass(frozen=True)
class HealthLimits:
    """What the run needs (see the module docstring for where each limit comes from).

    Attributes
    ----------
    min_rate_fraction : float
        The volume rate, and the trackers' rate, must be at least this
        fraction of the rate they are fed at (default 0.8).
    max_late_fraction : float
        At most this fraction of the control steps may start late (default 0.01).
    window_s : float
        The span, in seconds, each check looks back over (default 5 s).
    """

    min_rate_fraction: float = 0.8
    max_late_fraction: float = 0.01
    window_s: float = 5.0

    def __post_init__(self) -> None:
        if not (0.0 < self.min_rate_fraction <= 1.0):
            raise ValueError(f"min_rate_fraction must be in (0, 1], got {self.min_rate_fraction}")
        if not (0.0 <= self.max_late_fraction < 1.0):
            raise ValueError(f"max_late_fraction must be in [0, 1), got {self.max_late_fraction}")
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"window_s must be positive, got {self.window_s}")


@dataclass(frozen=True)
class Health:
    """The verdict on one span of a run.

    Attributes
    ----------
    degraded : bool
        Whether any check failed.
    reasons : tuple of str
        One sentence per failed check, in the user's terms, with the figures.
    kinds : tuple of str
        The failed checks' names (``"volume rate"``, ``"tracking rate"``,
        ``"control loop"``, ``"robot watchdog"``), in the order of ``reasons``.
    span_s : float
        The span the figures are over (seconds).
    volume_rate_hz, needed_rate_hz, tracked_rate_hz : float or None
        Volumes handed to the trackers per second, the rate the source fed
        them at, and the volumes the trackers took per second.
    late_fraction : float or None
        Fraction of the control steps that started late.
    watchdog_trips : int
        Watchdog trips within the span.
    """

    degraded: bool
    reasons: tuple[str, ...]
    kinds: tuple[str, ...]
    span_s: float
    volume_rate_hz: float | None = None
    needed_rate_hz: float | None = None
    tracked_rate_hz: float | None = None
    late_fraction: float | None = None
    watchdog_trips: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["reasons"], d["kinds"] = list(self.reasons), list(self.kinds)
        return d


def _delta(a, b) -> int | None:
    return None if a is None or b is None else b - a


def assess(start: LoopSample, end: LoopSample, *, rate_hz: float | None, control_hz: float | None = None,
           limits: HealthLimits = HealthLimits()) -> Health:
    """Judge the span from ``start`` to ``end``.

    Parameters
    ----------
    start, end : LoopSample
        Two readings of the same loop, ``end`` the later.
    rate_hz : float or None
        The source's nominal volume rate (the simulated scanner's); None: the
        rate at which volumes arrived (``arrived``), for an outside sender.
    control_hz : float or None
        The control loop's rate (None: no control loop to check).
    limits : HealthLimits

    Returns
    -------
    Health
        Not degraded where nothing can be judged (a zero span, or a sender
        that sent nothing: nothing was needed).
    """
    span = float(end.t_s - start.t_s)
    if not (span > 0):
        return Health(False, (), (), max(span, 0.0))
    reasons: list[tuple[str, str]] = []
    volumes = end.volumes - start.volumes
    volume_rate = volumes / span
    arrived = _delta(start.arrived, end.arrived)
    if rate_hz is not None:
        needed = float(rate_hz)
    elif arrived is not None:
        needed = arrived / span
    else:
        needed = None
    pct = f"{100 * limits.min_rate_fraction:.0f} %"
    if needed is not None and needed > 0 and volume_rate < limits.min_rate_fraction * needed:
        source = "the scanner's" if rate_hz is not None else "the sender's"
        reasons.append(("volume rate", f"{volume_rate:.1f} volumes/s of {source} {needed:.1f} "
                                       f"(under {pct}: the loop is falling behind)"))
    tracked = volumes - (end.skipped - start.skipped)
    tracked_rate = tracked / span
    if volumes > 0 and tracked_rate < limits.min_rate_fraction * volume_rate:
        reasons.append(("tracking rate", f"the trackers took {tracked_rate:.1f} of {volume_rate:.1f} volumes/s "
                                         f"(under {pct}: the others were skipped, the trackers were busy)"))
    late = None
    overruns = _delta(start.control_overruns, end.control_overruns)
    if control_hz is not None and overruns is not None:
        late = overruns / (span * float(control_hz))
        if late > limits.max_late_fraction:
            reasons.append(("control loop", f"the {control_hz / 1e3:g} kHz control loop missed "
                                            f"{100 * late:.2f} % of its steps (a period or more late; limit "
                                            f"{100 * limits.max_late_fraction:g} %)"))
    trips = _delta(start.watchdog_trips, end.watchdog_trips) or 0
    if trips > 0:
        reasons.append(("robot watchdog", f"the robot's watchdog braked it {trips} time{'s' if trips > 1 else ''} "
                                          "(the control loop fell silent)"))
    return Health(bool(reasons), tuple(r for _, r in reasons), tuple(k for k, _ in reasons), span,
                  volume_rate, needed, tracked_rate, late, trips)


class HealthMonitor:
    """Keeps the recent samples of a live loop and judges the last ``limits.window_s`` after each one.

    Parameters
    ----------
    rate_hz, control_hz, limits
        As for :func:`assess`.

    Notes
    -----
    :meth:`update` returns a line to show when the run becomes degraded, when
    the reasons change, or when it recovers; :meth:`summary` the verdict on
    the whole run: degraded if any window was, or if the whole run is when it
    was too short for a window.
    """

    def __init__(self, *, rate_hz: float | None, control_hz: float | None = None,
                 limits: HealthLimits = HealthLimits()):
        self.rate_hz = rate_hz
        self.control_hz = control_hz
        self.limits = limits
        self._samples: deque[LoopSample] = deque()
        self._first: LoopSample | None = None
        self._last: LoopSample | None = None
        self._kinds: tuple[str, ...] = ()
        self._worst: dict[str, Health] = {}
        self._degraded_s = 0.0
        self._windows = 0
        self.current: Health | None = None

    def _judge(self, start: LoopSample, end: LoopSample) -> Health:
        return assess(start, end, rate_hz=self.rate_hz, control_hz=self.control_hz, limits=self.limits)

    def update(self, sample: LoopSample) -> str | None:
        """Add a sample (later than the previous one); a line to show, or None."""
        if self._first is None:
            self._first = sample
        previous, self._last = self._last, sample
        self._samples.append(sample)
        while len(self._samples) > 2 and sample.t_s - self._samples[1].t_s >= self.limits.window_s:
            self._samples.popleft()
        if sample.t_s - self._samples[0].t_s < self.limits.window_s - 1e-9:
            return None  # not yet a whole window
        health = self._judge(self._samples[0], sample)
        self.current = health
        self._windows += 1
        if health.degraded and previous is not None:
            self._degraded_s += sample.t_s - previous.t_s
        for kind in health.kinds:
            old = self._worst.get(kind)
            if old is None or _worse(kind, health, old):
                self._worst[kind] = health
        kinds, self._kinds = self._kinds, health.kinds
        if health.kinds == kinds:
            return None
        if health.degraded:
            return "below real time: " + "; ".join(health.reasons)
        return "back to real time"

    def summary(self) -> dict:
        """The verdict on the whole run, for its JSON and report.

        ``degraded`` (bool); ``degraded_reasons``: one sentence per failed check, with the worst
        window's figures (the robot watchdog: its trips over the whole run; a run shorter than one
        window: the whole run's figures); ``degraded_s``: the seconds judged degraded;
        ``health_limits``: the limits applied.
        """
        reasons: dict[str, str] = {}
        for kind, health in self._worst.items():
            reasons[kind] = health.reasons[health.kinds.index(kind)]
        degraded_s = self._degraded_s
        if self._first is not None and self._last is not None and self._last is not self._first:
            whole = self._judge(self._first, self._last)
            for kind, reason in zip(whole.kinds, whole.reasons):
                if kind == "robot watchdog" or not self._windows:
                    reasons[kind] = reason
            if not self._windows and whole.degraded:
                degraded_s = whole.span_s
        order = ("volume rate", "tracking rate", "control loop", "robot watchdog")
        return {"degraded": bool(reasons), "degraded_reasons": [reasons[k] for k in order if k in reasons],
                "degraded_s": round(degraded_s, 1), "health_limits": asdict(self.limits)}


def _worse(kind: str, new: Health, old: Health) -> bool:
    """Whether ``new`` shows the failed check ``kind`` worse than ``old`` does."""
    if kind == "volume rate":
        return new.volume_rate_hz / max(new.needed_rate_hz, 1e-9) < old.volume_rate_hz / max(old.needed_rate_hz, 1e-9)
    if kind == "tracking rate":
        return new.tracked_rate_hz / max(new.volume_rate_hz, 1e-9) < old.tracked_rate_hz / max(old.volume_rate_hz, 1e-9)
    if kind == "control loop":
        return new.late_fraction > old.late_fraction
    return new.watchdog_trips > old.watchdog_trips
