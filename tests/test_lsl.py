"""An EKG over Lab Streaming Layer: a real recorded ECG replayed by another process, R-peaks found as it streams.

The recording is pyhrv's sample ECG (tests/data/pyhrv_sample_ecg.txt: a BITalino lead at 1000 Hz, real).
Its R-peaks are found offline by the same NeuroKit2 detector on the whole excerpt; the streamed source
must report those peaks (within 10 ms: a sliding window, not the whole signal), each once, on the host
clock, and after they happened.
"""

from __future__ import annotations

import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

pylsl = pytest.importorskip("pylsl")
nk = pytest.importorskip("neurokit2")

from echoguide.lsl import LslEkgSource, RPeakDetector, parse_lsl_spec  # noqa: E402

ECG = np.loadtxt(Path(__file__).parent / "data" / "pyhrv_sample_ecg.txt", comments="#")
FS = 1000.0
EXCERPT_S = 8.0
WAIT_S = 120.0

REPLAY = """
import sys, numpy as np
from echoguide.lsl import EkgReplay
x = np.loadtxt(sys.argv[1], comments="#")[: int(float(sys.argv[3]) * 1000)]
r = EkgReplay(x, 1000.0, name=sys.argv[2])
sys.stdin.readline()  # go
import threading
th = threading.Thread(target=r.run); th.start()
while r.first_sample_s is None: pass
print(repr(r.first_sample_s), flush=True)
th.join()
print("done", flush=True)
"""


def _offline_peaks_s(x):
    _, info = nk.ecg_peaks(nk.ecg_clean(x, sampling_rate=int(FS)), sampling_rate=int(FS))
    return np.asarray(info["ECG_R_Peaks"], dtype=float) / FS


def test_the_recording_is_an_ecg_with_plausible_beats():
    peaks = _offline_peaks_s(ECG[: int(EXCERPT_S * FS)])
    rr = np.diff(peaks)
    assert 6 <= peaks.size <= 20 and np.all((rr > 0.33) & (rr < 1.5))  # 40-180 beats a minute


def test_streaming_detector_matches_the_offline_peaks_chunk_by_chunk():
    """No network: the sliding-window detector fed 20 ms chunks finds the whole-signal peaks."""
    x = ECG[: int(EXCERPT_S * FS)]
    ref = _offline_peaks_s(x)
    det = RPeakDetector(FS)
    t = np.arange(x.size) / FS
    got = []
    for i in range(0, x.size, 20):
        got += det.update(t[i:i + 20], x[i:i + 20])
    got = np.asarray(got)
    assert np.all(np.diff(got) > 0.25)  # each beat once
    matched = [np.min(np.abs(ref - g)) < 0.010 for g in got]
    assert all(matched), (got, ref)  # no false peaks
    inside = ref[ref < x.size / FS - det.settle_s]
    assert got.size >= inside.size - 1  # at most the first beat lost to the window's start


@pytest.mark.slow
@pytest.mark.realtime
def test_lsl_ekg_source_reports_the_r_peaks_of_a_real_ecg_replayed_by_another_process():
    name = f"echoguide-test-{uuid.uuid4().hex[:8]}"
    ref = _offline_peaks_s(ECG[: int(EXCERPT_S * FS)])
    proc = subprocess.Popen([sys.executable, "-c", REPLAY, str(Path(__file__).parent / "data" / "pyhrv_sample_ecg.txt"),
                             name, str(EXCERPT_S)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        src = LslEkgSource(name, resolve_timeout_s=60.0)
        try:
            proc.stdin.write("go\n")
            proc.stdin.flush()
            first = float(proc.stdout.readline())
            got, deadline = [], time.monotonic() + WAIT_S
            while time.monotonic() < deadline and len(got) < ref.size - 1:
                for p in src.poll():
                    assert p <= time.perf_counter()  # reported after it happened, on the host clock
                    got.append(p)
                time.sleep(0.02)
        finally:
            src.close()
        assert proc.stdout.readline().strip() == "done"
    finally:
        proc.kill()
        proc.wait(10)
    t = np.asarray(got) - (first + src._offset_s)  # seconds into the recording
    assert len(got) >= ref.size - 1
    for p in t:
        assert np.min(np.abs(ref - p)) < 0.010, (t, ref)


def test_lsl_spec():
    assert parse_lsl_spec("lsl://BITalino ECG") == "BITalino ECG"
    for bad in ("lsl://", "igtl://x", "lsl://x?y"):
        with pytest.raises(ValueError):
            parse_lsl_spec(bad)
    with pytest.raises(ConnectionError, match="no LSL stream"):
        LslEkgSource(f"nothing-{uuid.uuid4().hex}", resolve_timeout_s=0.5)
