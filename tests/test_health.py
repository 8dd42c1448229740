"""echoguide.health: the live loop's real-time verdict from synthetic counters (ground truth by construction)."""

from __future__ import annotations

import pytest

from echoguide.health import Health, HealthLimits, HealthMonitor, LoopSample, assess

RATE = 25.0
CONTROL = 1000.0


def servo_samples(seconds: int, *, rate=RATE, skipped_per_s=0.0, late_per_s=0.0, trips_at=()):
    """One sample a second of a servo run: ``rate`` volumes/s, the trackers skipping ``skipped_per_s``,
    ``late_per_s`` late control steps a second, a watchdog trip at each second in ``trips_at``."""
    out = []
    for t in range(seconds + 1):
        out.append(LoopSample(float(t), round(rate * t), round(skipped_per_s * t), None, round(late_per_s * t),
                              sum(1 for s in trips_at if s <= t)))
    return out


def test_a_run_at_the_scanners_rate_is_healthy():
    s = servo_samples(5)
    h = assess(s[0], s[-1], rate_hz=RATE, control_hz=CONTROL)
    assert not h.degraded and h.reasons == () and h.kinds == ()
    assert h.volume_rate_hz == pytest.approx(25.0) and h.tracked_rate_hz == pytest.approx(25.0)
    assert h.late_fraction == 0.0 and h.watchdog_trips == 0 and h.span_s == 5.0


@pytest.mark.parametrize("rate, degraded", [(25.0, False), (20.0, False), (19.8, True), (5.0, True)])
def test_volume_rate_under_the_stated_fraction_of_the_source_rate(rate, degraded):
    s = servo_samples(10, rate=rate)
    h = assess(s[0], s[-1], rate_hz=RATE)  # limit: 0.8 x 25 = 20 volumes/s
    assert h.degraded is degraded
    if degraded:
        assert h.kinds == ("volume rate",)
        assert h.reasons[0].startswith(f"{rate:.1f} volumes/s of the scanner's 25.0 (under 80 %")


def test_trackers_skipping_volumes():
    s = servo_samples(5, skipped_per_s=10.0)  # 15 of 25 volumes/s tracked: 60 %
    h = assess(s[0], s[-1], rate_hz=RATE)
    assert h.kinds == ("tracking rate",) and h.tracked_rate_hz == pytest.approx(15.0)
    assert "took 15.0 of 25.0 volumes/s" in h.reasons[0]
    s = servo_samples(5, skipped_per_s=4.0)  # 21 of 25: 84 %, within the limit
    assert not assess(s[0], s[-1], rate_hz=RATE).degraded


def test_control_overruns_as_a_fraction_of_the_steps():
    s = servo_samples(5, late_per_s=10.0)  # exactly 1 %: not over the limit
    assert not assess(s[0], s[-1], rate_hz=RATE, control_hz=CONTROL).degraded
    s = servo_samples(5, late_per_s=28.4)  # 142 late steps in 5 s
    h = assess(s[0], s[-1], rate_hz=RATE, control_hz=CONTROL)
    assert h.kinds == ("control loop",) and h.late_fraction == pytest.approx(142 / 5000)
    assert "missed 2.84 % of its steps (a period or more late; limit 1 %)" in h.reasons[0]
    # no control loop (an outside sender): overruns are not judged
    assert not assess(s[0], s[-1], rate_hz=RATE, control_hz=None).degraded


def test_any_watchdog_trip_degrades_the_span_it_falls_in():
    s = servo_samples(10, trips_at=(3,))
    h = assess(s[0], s[5], rate_hz=RATE, control_hz=CONTROL)
    assert h.kinds == ("robot watchdog",) and h.watchdog_trips == 1 and "braked it 1 time " in h.reasons[0]
    assert not assess(s[5], s[10], rate_hz=RATE, control_hz=CONTROL).degraded


def test_the_issues_degraded_run_gives_every_reason():
    """Issue 22: 3-7 volumes/s instead of 25, a watchdog trip and 142 control overruns (here in 10 s)."""
    s = servo_samples(10, rate=5.0, late_per_s=14.2, trips_at=(6,))
    h = assess(s[0], s[-1], rate_hz=RATE, control_hz=CONTROL)
    assert h.degraded and h.kinds == ("volume rate", "control loop", "robot watchdog")


def test_an_outside_sender_is_judged_against_its_own_arrival_rate():
    # the sender sends 10/s and every one is handed on: healthy, however far under 25 that is
    a, b = LoopSample(0.0, 0, 0, arrived=0), LoopSample(5.0, 50, 0, arrived=50)
    assert not assess(a, b, rate_hz=None).degraded
    # 25/s arrive, 12/s are handed on (the rest replaced in the source's slot): degraded
    a, b = LoopSample(0.0, 0, 0, arrived=0), LoopSample(5.0, 60, 0, arrived=125)
    h = assess(a, b, rate_hz=None)
    assert h.kinds == ("volume rate",) and "12.0 volumes/s of the sender's 25.0" in h.reasons[0]
    # a sender that sends nothing needs nothing
    assert not assess(a, LoopSample(5.0, 0, 0, arrived=0), rate_hz=None).degraded


def test_from_metrics_reads_the_live_loops_metrics():
    m = {"frames": 120, "dropped_volumes": {"instrument": 3, "target": 7}, "control_overruns": 42,
         "robot_watchdog_trips": 1}
    assert LoopSample.from_metrics(4.0, m) == LoopSample(4.0, 120, 7, None, 42, 1)
    # the servo loop's missed steps (a whole period late) are what counts, not every step begun late
    m = {"frames": 120, "dropped_volumes": {}, "control_overruns": 900, "control_missed_steps": 12}
    assert LoopSample.from_metrics(4.0, m).control_overruns == 12
    m = {"frames": 9, "dropped_volumes": {}, "tip_error_rms_mm": None}  # RealtimeTracking's
    assert LoopSample.from_metrics(1.0, m, arrived=11) == LoopSample(1.0, 9, 0, 11, None, None)


def test_zero_span_is_not_judged():
    s = LoopSample(3.0, 10)
    assert assess(s, s, rate_hz=RATE) == Health(False, (), (), 0.0)


def test_limits_are_checked():
    with pytest.raises(ValueError, match="min_rate_fraction"):
        HealthLimits(min_rate_fraction=0.0)
    with pytest.raises(ValueError, match="window_s"):
        HealthLimits(window_s=0.0)


def _feed(monitor, samples):
    return [(s.t_s, line) for s in samples if (line := monitor.update(s)) is not None]


def test_monitor_warns_once_on_entering_and_once_on_leaving():
    # 10 s at 25/s, then 10 s at 5/s, then 10 s at 25/s again
    counts, n = [], 0
    for t in range(31):
        counts.append(n)
        n += 5 if 10 <= t < 20 else 25
    samples = [LoopSample(float(t), counts[t], 0, None, 0, 0) for t in range(31)]
    mon = HealthMonitor(rate_hz=RATE, control_hz=CONTROL)
    lines = _feed(mon, samples)
    # the window ending at 12 s holds 3 s at 25/s and 2 s at 5/s: 17/s (at 11 s: 21/s); back to 21/s at 24 s
    assert [t for t, _ in lines] == [12.0, 24.0]
    assert lines[0][1].startswith("below real time: ") and "volumes/s of the scanner's 25.0" in lines[0][1]
    assert lines[1][1] == "back to real time"
    s = mon.summary()
    assert s["degraded"] is True and s["degraded_s"] == 12.0  # windows ending at 12..23 s
    assert len(s["degraded_reasons"]) == 1 and s["degraded_reasons"][0].startswith("5.0 volumes/s")  # the worst
    assert s["health_limits"] == {"min_rate_fraction": 0.8, "max_late_fraction": 0.01, "window_s": 5.0}


def test_monitor_says_nothing_on_a_healthy_run():
    mon = HealthMonitor(rate_hz=RATE, control_hz=CONTROL)
    assert _feed(mon, servo_samples(30, late_per_s=2.0)) == []
    assert mon.summary()["degraded"] is False and mon.summary()["degraded_reasons"] == []


def test_monitor_reports_every_watchdog_trip_of_the_run():
    mon = HealthMonitor(rate_hz=RATE, control_hz=CONTROL)
    lines = _feed(mon, servo_samples(40, trips_at=(7, 30)))
    assert [line for _, line in lines].count("back to real time") == 2
    reasons = mon.summary()["degraded_reasons"]
    assert reasons == ["the robot's watchdog braked it 2 times (the control loop fell silent)"]


def test_monitor_judges_a_run_shorter_than_one_window_as_a_whole():
    mon = HealthMonitor(rate_hz=RATE, control_hz=CONTROL)
    assert _feed(mon, servo_samples(3, rate=7.0)) == []  # no whole window: no live line
    s = mon.summary()
    assert s["degraded"] and s["degraded_reasons"][0].startswith("7.0 volumes/s") and s["degraded_s"] == 3.0
    assert HealthMonitor(rate_hz=RATE).summary()["degraded"] is False  # no sample at all
