"""HTML report of a live run (``echoguide demo --headless --report DIR``): plots and tables in one file.

:func:`write_run_report` takes a run's final metrics (the dict
:meth:`echoguide.runtime.servo_loop.RealtimeServo.metrics` returns) and its logs
(:meth:`~echoguide.runtime.servo_loop.RealtimeServo.traces`) and writes, atomically:

``report.html``
    Self-contained (plots embedded as PNG data URIs): the settings, the
    metrics table, the tip following the target, the tip error over time,
    the latency distribution per tracker and the tracking timeline.
``metrics.json``
    The same metrics and settings, machine-readable.
``run.png``, ``latency.png``
    The plots as files.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping

import numpy as np

from echoguide.experiments._output import new_figure, png_bytes, prepare_out_dir, write_bytes_atomic
from echoguide.io import write_json_atomic

__all__ = ["write_run_report"]

_ROWS = (
    ("degraded", "fell below real time (reasons below)", "", 0),
    ("degraded_s", "time judged below real time", "s", 1),
    ("duration_s", "run length", "s", 1),
    ("frames", "volumes acquired", "", 0),
    ("frames_dropped", "volumes skipped by a busy tracker", "", 0),
    ("latency_ms_median", "acquisition to pose, median", "ms", 1),
    ("latency_ms_p99", "acquisition to pose, p99", "ms", 1),
    ("imaging_delay_ms", "of which modelled imaging delay (scanner to PC)", "ms", 1),
    ("receive_to_pose_median_ms", "volume received to pose, median (echoguide's share)", "ms", 1),
    ("receive_to_pose_p99_ms", "volume received to pose, p99", "ms", 1),
    ("tip_error_rms_mm_all", "robot tip error RMS (whole run after settling)", "mm", 2),
    ("tip_error_max_mm_all", "robot tip error max (whole run after settling)", "mm", 2),
    ("instrument_found", "instrument found in", "%", 1),
    ("target_found", "target found in", "%", 1),
    ("control_overruns", "1 kHz control steps that started late", "", 0),
    ("control_missed_steps", "1 kHz control steps missed (begun a period or more late)", "", 0),
    ("control_step_max_ms", "longest interval between control steps", "ms", 1),
    ("robot_watchdog_trips", "robot command watchdog trips (control loop silent 25 ms)", "", 0),
    ("control_real_time", "control thread under SCHED_FIFO", "", 0),
    ("tracking_real_time", "trackers and the thread feeding them under SCHED_FIFO", "", 0),
)


def _flat(metrics: Mapping) -> dict:
    m = dict(metrics)
    r = m.get("receive_to_pose_ms") or {}
    m["receive_to_pose_median_ms"] = r.get("median")
    m["receive_to_pose_p99_ms"] = r.get("p99")
    f = m.get("found_fraction") or {}
    for name in ("instrument", "target"):
        m[f"{name}_found"] = None if f.get(name) is None else 100.0 * f[name]
    return m


def _heart_table(heart) -> str:
    """The beating heart's figures beside the thesis' (no prediction), as HTML; '' without them."""
    if not heart:
        return ""
    th = heart.get("thesis") or {}
    rows = "".join(f"<tr><td>{label}</td><td class=n>{_cell(heart.get(key), nd)}</td>"
                   f"<td class=n>{_cell(th.get(tkey), nd)}</td><td>{unit}</td></tr>"
                   for label, key, tkey, unit, nd in (("tip error RMS", "tip_rms_mm", "rms_mm", "mm", 2),
                                                      ("tip error max", "tip_max_mm", "max_mm", "mm", 2),
                                                      ("lag behind the target", "lag_ms", "lag_ms", "ms", 0)))
    return (f"<h2>Beating heart at {_cell(heart.get('bpm'), 0)} bpm</h2>"
            "<table><tr><th>quantity</th><th>this run</th><th>thesis (no prediction)</th><th>unit</th></tr>"
            f"{rows}</table>")


def _cell(v, nd: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)) and nd == 0:
        return str(int(v))
    return f"{float(v):.{nd}f}"


def _plot_run(traces: Mapping, settle_s: float) -> bytes | None:
    t = np.asarray(traces.get("t_s", ()), dtype=float)
    if t.size < 2:
        return None
    fig = new_figure(8.0, 5.2)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    tip, want = np.asarray(traces["tip_axis_mm"]), np.asarray(traces["target_axis_mm"])
    ref = float(np.mean(want))
    ax1.plot(t, want - ref, color="0.2", lw=1.2, label="target + offset (truth)")
    ax1.plot(t, tip - ref, color="tab:red", lw=1.0, label="robot tip (truth)")
    ax1.set_ylabel("along the motion axis (mm)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title("The robot's tip following the target")
    err = np.asarray(traces["error_mm"])
    ax2.plot(t, err, color="tab:blue", lw=0.8)
    ax2.axvspan(t[0], min(settle_s, t[-1]), color="0.9", label="registration and approach (not counted)")
    ax2.set_ylabel("tip error |tip - desired| (mm)")
    ax2.set_xlabel("time (s)")
    ax2.legend(loc="upper right", fontsize=8)
    return png_bytes(fig)


def _plot_latency(traces: Mapping) -> bytes | None:
    res = np.asarray(traces.get("results", np.empty((0, 4))), dtype=float).reshape(-1, 4)
    names = np.asarray(traces.get("result_tracker", ()), dtype=object)
    if res.shape[0] == 0:
        return None
    fig = new_figure(8.0, 5.2)
    ax1, ax2 = fig.subplots(2, 1)
    found = res[:, 3] > 0.5
    lat_all = 1e3 * (res[:, 2] - res[:, 0])
    top = float(np.percentile(lat_all[found], 99.5)) * 1.15 if found.any() else 1.0
    for name, colour in (("instrument", "tab:orange"), ("target", "tab:green")):
        sel = (names == name) & found
        if sel.any():
            lat = lat_all[sel]
            ax1.hist(np.minimum(lat, top), bins=np.linspace(0.0, top, 41), alpha=0.6, color=colour,
                     label=f"{name}: median {np.median(lat):.1f}, p99 {np.percentile(lat, 99):.1f} ms")
            ax2.plot(res[sel, 0], lat, ".", ms=2.5, color=colour, label=name)
        lost = (names == name) & ~found
        if lost.any():
            ax2.plot(res[lost, 0], np.zeros(int(lost.sum())), "x", ms=4, color=colour,
                     label=f"{name} lost ({int(lost.sum())})")
    rec = 1e3 * (res[found, 2] - res[found, 1])
    if rec.size:  # echoguide's own share: from the volume's arrival (after the scanner's delay)
        ax1.hist(np.minimum(rec, top), bins=np.linspace(0.0, top, 41), histtype="step", color="k",
                 label=f"both, received to pose: median {np.median(rec):.1f}, p99 {np.percentile(rec, 99):.1f} ms")
    ax1.set_xlabel(f"acquisition (colours) or arrival (black) to pose (ms; the last bin holds everything above "
                   f"{top:.0f})")
    ax1.set_ylabel("pose results")
    ax1.legend(fontsize=8)
    ax1.set_title("Latency and tracking")
    ax2.set_xlabel("acquisition time (s)")
    ax2.set_ylabel("acquisition to pose (ms)")
    ax2.legend(fontsize=8, loc="upper right")
    return png_bytes(fig)


def write_run_report(out_dir, metrics: Mapping, traces: Mapping, *, settings: Mapping | None = None,
                     title: str = "echoguide run", settle_s: float = 0.0) -> dict:
    """Write ``report.html``, ``metrics.json`` and the plots into ``out_dir``; returns their paths.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Created if missing; existing report files are replaced atomically.
    metrics : mapping
        Final metrics of the run (JSON-able values).
    traces : mapping
        ``t_s``, ``error_mm``, ``tip_axis_mm``, ``target_axis_mm`` (n,) and
        ``results`` (m, 4: acquired_s, received_s, published_s, found) with
        ``result_tracker`` (m,), as :meth:`RealtimeServo.traces` returns.
    settings : mapping, optional
        What was run (shown at the top and stored in metrics.json).
    settle_s : float
        Start of the counted part of the run (shaded in the error plot).
    """
    out = prepare_out_dir(out_dir)
    settings = dict(settings or {})
    paths = {}
    images = []
    for name, data in (("run", _plot_run(traces, settle_s)), ("latency", _plot_latency(traces))):
        if data is None:
            continue
        write_bytes_atomic(out / f"{name}.png", data)
        paths[name] = str(out / f"{name}.png")
        images.append((name, base64.b64encode(data).decode("ascii")))
    write_json_atomic(out / "metrics.json", {"settings": settings, "metrics": dict(metrics)})
    paths["json"] = str(out / "metrics.json")
    flat = _flat(metrics)
    rows = "\n".join(f"<tr><td>{html.escape(label)}</td><td class=n>{_cell(flat.get(key), nd)}</td>"
                     f"<td>{html.escape(unit)}</td></tr>" for key, label, unit, nd in _ROWS if key in flat)
    sets = "\n".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
                     for k, v in settings.items())
    health = ""
    if metrics.get("degraded"):
        items = "".join(f"<li>{html.escape(str(r))}</li>" for r in metrics.get("degraded_reasons") or ())
        health = (f'<p class=warn><b>This run fell below real time</b> (its figures are not those of a '
                  f'machine that keeps up):</p><ul class=warn>{items}</ul>')
    elif "degraded" in metrics:
        health = "<p>The run kept up with real time (volume rate, tracking rate, control loop, robot watchdog).</p>"
    heart = _heart_table(metrics.get("heart"))
    figs = "\n".join(f'<figure><img alt="{n}" src="data:image/png;base64,{b}"></figure>' for n, b in images)
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font: 15px/1.45 system-ui, sans-serif; max-width: 60em; margin: 2em auto; padding: 0 1em; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
td, th {{ border-bottom: 1px solid #ddd; padding: 0.25em 0.8em; text-align: left; }}
td.n {{ text-align: right; font-variant-numeric: tabular-nums; }}
img {{ max-width: 100%; }}
.warn {{ color: #a40000; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<h2>Settings</h2>
<table>{sets}</table>
<h2>Results</h2>
{health}
<table><tr><th>quantity</th><th>value</th><th>unit</th></tr>
{rows}</table>
{heart}
<p>Latency is measured from a volume's acquisition (simulated scanner clock) to the moment a pose computed
from it is available to the control loop; the imaging delay part models the scanner and its link.
Tip error is the true robot tip against the true target plus the desired offset (the simulator's
ground truth), 3-D distance.</p>
{figs}
</body></html>
"""
    write_bytes_atomic(out / "report.html", page.encode("utf-8"))
    paths["html"] = str(out / "report.html")
    return paths
