"""Closed-loop frequency response of the simulated robot with the thesis' PD gains (Fig. 4.4).

A frequency sweep drives the wrist target with a 0.5 mm sinusoid along one
axis (small enough that no force limit is reached, so the loop is linear),
runs the 1 kHz loop past its transient and fits a sine to the wrist's true
position: gain (dB) and phase (degrees) per frequency
(:func:`echoguide.experiments.response.closed_loop_response`). Reported: the
-3 dB frequency (thesis: 7 Hz), the resonant peak, and the equivalent
response delay ``-phase / (360 f)`` between 0.5 and 15 Hz (thesis: 30-50 ms).

Outputs (``out_dir``, atomically): ``bode.json``, ``bode.md``, ``fig4_4_bode.png``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide.experiments._output import new_figure, png_bytes, prepare_out_dir, thesis_figures, write_bytes_atomic
from echoguide.io import write_json_atomic

__all__ = ["BodeResult", "run_bode_experiment"]


@dataclass(frozen=True)
class BodeResult:
    """Sweep figures (``summary``) and the files written (``paths``)."""

    summary: dict
    paths: dict

    def summary_text(self) -> str:
        s = self.summary
        return (f"closed-loop -3 dB at {s['bandwidth_hz']:.2f} Hz (thesis {s['thesis_bandwidth_hz']} Hz), "
                f"peak {s['peak_db']:.1f} dB at {s['peak_hz']:.1f} Hz; response delay "
                f"{s['delay_ms_range_0p5_15hz'][0]:.0f}-{s['delay_ms_range_0p5_15hz'][1]:.0f} ms between 0.5 and 15 Hz")


def run_bode_experiment(out_dir, *, quick: bool = False, f_min_hz: float = 0.5, f_max_hz: float = 30.0,
                        progress: bool = False) -> BodeResult:
    """Sweep ``f_min_hz``..``f_max_hz`` (log-spaced; 40 points, 16 with ``quick``) and write the outputs.

    ``progress``: a progress bar over the frequencies on stderr.
    """
    from echoguide._progress import Progress
    from echoguide.experiments.response import closed_loop_response

    if not (0 < f_min_hz < f_max_hz and math.isfinite(f_max_hz)):
        raise ValueError(f"need 0 < f_min_hz < f_max_hz, got {f_min_hz}, {f_max_hz}")
    out = prepare_out_dir(out_dir)
    freqs = np.geomspace(f_min_hz, f_max_hz, 16 if quick else 40)
    with Progress("bode", total=len(freqs), unit="freq", enabled=progress) as bar:
        resp = closed_loop_response(freqs, periods=4 if quick else 6, on_frequency=lambda f_hz: bar.update(1))
    gain, phase = resp.gain_db, np.unwrap(np.radians(resp.phase_deg))
    delay_ms = -np.degrees(phase) / (360.0 * freqs) * 1e3
    band = (freqs >= 0.5) & (freqs <= 15.0)
    i_peak = int(np.argmax(gain))
    thesis = thesis_figures("robot_servo")
    summary = {"bandwidth_hz": resp.bandwidth_hz(), "peak_db": float(gain[i_peak]), "peak_hz": float(freqs[i_peak]),
               "delay_ms_range_0p5_15hz": [float(delay_ms[band].min()), float(delay_ms[band].max())],
               "thesis_bandwidth_hz": thesis["bandwidth_minus3dB_hz"],
               "kp_N_per_mm": thesis["kp_N_per_mm"], "kd_N_per_mm_s": thesis["kd_N_per_mm_per_s"],
               "frequency_hz": freqs.round(4).tolist(), "gain_db": gain.round(3).tolist(),
               "phase_deg": np.degrees(phase).round(2).tolist(), "quick": bool(quick)}
    paths = {"json": out / "bode.json", "markdown": out / "bode.md", "fig4_4": out / "fig4_4_bode.png"}
    write_bytes_atomic(paths["fig4_4"], _plot(freqs, gain, np.degrees(phase), summary))
    md = ["# Closed-loop frequency response (thesis Fig. 4.4)", "",
          f"PD gains kp = {summary['kp_N_per_mm']} N/mm, kd = {summary['kd_N_per_mm_s']} N/(mm/s); simulated "
          "Phantom-like plant (0.228 kg, 8.5 N saturation, 0.02 mm encoders), 1 kHz loop.", "",
          "| figure | echoguide | thesis |", "|---|---|---|",
          f"| -3 dB frequency (Hz) | {summary['bandwidth_hz']:.2f} | {summary['thesis_bandwidth_hz']} |",
          f"| resonant peak (dB) | {summary['peak_db']:.1f} at {summary['peak_hz']:.1f} Hz | underdamped (Fig. 4.4) |",
          f"| response delay 0.5-15 Hz (ms) | {summary['delay_ms_range_0p5_15hz'][0]:.0f}-"
          f"{summary['delay_ms_range_0p5_15hz'][1]:.0f} | 30-50 |", ""]
    write_bytes_atomic(paths["markdown"], "\n".join(md).encode("utf-8"))
    write_json_atomic(paths["json"], {"experiment": "bode", **summary})
    return BodeResult(summary, {k: str(v) for k, v in paths.items()})


def _plot(freqs, gain, phase_deg, summary) -> bytes:
    fig = new_figure(6.5, 5.0)
    ax1 = fig.add_subplot(2, 1, 1)
    ax1.semilogx(freqs, gain, "-o", ms=3)
    ax1.axhline(-3.0, color="0.5", ls="--", lw=0.8)
    ax1.axvline(summary["bandwidth_hz"], color="C3", ls=":", lw=1.0, label=f"-3 dB at {summary['bandwidth_hz']:.1f} Hz")
    ax1.axvline(summary["thesis_bandwidth_hz"], color="0.3", ls="-.", lw=0.8, label="thesis: 7 Hz")
    ax1.set_ylabel("magnitude (dB)")
    ax1.set_title("Closed-loop response, PD kp 0.22 N/mm, kd 0.005 N/(mm/s)")
    ax1.legend(fontsize=8)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    ax2.semilogx(freqs, phase_deg, "-o", ms=3, color="C1")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("frequency (Hz)")
    return png_bytes(fig)
