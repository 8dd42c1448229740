"""``echoguide record`` says how many volumes it dropped and why (issue 22 item 12).

The source hands the recorder only its newest volume, so a volume is dropped when a newer one arrives
while the recorder is still busy with the previous one. Volumes that arrive while the finished file is
being written (after the recording stopped) are not part of the recording and are reported apart: they
used to be counted as "dropped" (a 25 Hz playback recorded for 8 s "dropped 9", none of them missing
from the file).
"""

from __future__ import annotations

import json
import re
import threading

import numpy as np
import pytest

from echoguide.cli import main
from echoguide.stream import commands
from echoguide.stream.recorder import SequenceRecorder
from echoguide.volume import Volume

WAIT_S = 120.0


def _volume(k: int, shape=(16, 8, 8)) -> Volume:
    return Volume(np.full(shape, k % 255, np.uint8), np.diag([0.5, 0.5, 0.5, 1.0]), timestamp_s=0.04 * k,
                  frame_index=k)


def test_drop_reason_names_the_cause_and_the_figures():
    assert commands.drop_reason(0, busy_s=0.0, interval_s=0.04, track=False) is None
    assert commands.drop_reason(3, busy_s=0.093, interval_s=0.04, track=False) == (
        "the disk or the CPU was slower than the stream: writing one volume took up to 93 ms, while volumes "
        "came every 40 ms, and only the newest volume is kept")
    assert commands.drop_reason(1, busy_s=0.2, interval_s=None, track=True).startswith(
        "tracking is slower than the stream: tracking and writing one volume took up to 200 ms, and only")


class _Source:
    """A recording-like source of 10 volumes: 2 are replaced unseen while the 6th is handled, 7 more arrive
    while the file is being finished (the patched SequenceRecorder.close)."""

    def __init__(self):
        self.dropped = 0
        self.invalid = 0

    def __iter__(self):
        from echoguide.sim.source import SourceFrame

        for k in range(10):
            if k == 6:
                self.dropped += 2
            yield SourceFrame(_volume(k), None)

    def close(self):
        pass


def test_record_reports_drops_while_recording_apart_from_arrivals_after_it_stopped(tmp_path, monkeypatch, capsys):
    source = _Source()
    monkeypatch.setattr("echoguide.stream.sources.open_source", lambda spec, **kw: source)
    real_close = SequenceRecorder.close

    def close(self):
        source.dropped += 7  # the source keeps receiving while the file is written
        return real_close(self)

    monkeypatch.setattr(SequenceRecorder, "close", close)
    rec = tmp_path / "r.seq.nrrd"
    assert main(["record", "--source", "igtl://127.0.0.1:9?listen", "--out", str(rec), "--frames", "10",
                 "--quiet"]) == 0
    line = capsys.readouterr().out.strip()
    assert re.fullmatch(rf"echoguide record: 10 volumes -> {re.escape(str(rec))} in \d+\.\d+ s; skipped 0, dropped 2 "
                        r"\(the disk or the CPU was slower than the stream: writing one volume took up to \d+ ms, "
                        r"and only the newest volume is kept\)", line), line
    source.dropped = 0
    assert main(["record", "--source", "igtl://127.0.0.1:9?listen", "--out", str(tmp_path / "j.seq.nrrd"),
                 "--frames", "10", "--json", "--quiet"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["dropped"] == 2 and doc["arrived_after_stop"] == 7 and doc["frames"] == 10
    assert doc["dropped_reason"].startswith("the disk or the CPU was slower than the stream")
    assert doc["skipped"] == 0 and doc["skipped_reason"] is None


@pytest.mark.realtime
def test_dropped_is_what_is_missing_from_the_recording(tmp_path, capsys):
    """A 25 Hz sender of thesis-size volumes, numbered; ``record --frames 40``: ``dropped`` equals the volumes
    missing between the first and the last recorded one (ground truth: the sender's numbers), however many
    more arrived while the 50 MB file was being finished."""
    from echoguide.stream.codec import volume_to_image
    from echoguide.stream.transport import IgtlServer

    stop = threading.Event()
    with IgtlServer("127.0.0.1", 0) as sender:
        def send():
            while not sender.connections and not stop.wait(0.01):
                pass
            k = 0
            while not stop.is_set() and sender.connections:
                try:  # blocking send: nothing is lost on the sender's side
                    sender.connections[0].send(volume_to_image(_volume(k, (204, 48, 128))), timeout_s=WAIT_S)
                except ConnectionError:
                    return
                k += 1
                stop.wait(0.04)

        th = threading.Thread(target=send, daemon=True)
        th.start()
        rec = tmp_path / "r.seq.nrrd"
        try:
            assert main(["record", "--source", f"igtl://127.0.0.1:{sender.port}", "--out", str(rec), "--frames",
                         "40", "--json", "--quiet"]) == 0
        finally:
            stop.set()
            th.join(WAIT_S)
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    frames = json.loads((tmp_path / "r.seq.json").read_text())["frames"]
    numbers = np.rint(np.asarray([f["t_s"] for f in frames]) / 0.04).astype(int)
    assert len(numbers) == doc["frames"] == 40 and np.all(np.diff(numbers) >= 1)
    missing = int(numbers[-1] - numbers[0] + 1 - len(numbers)) + int(numbers[0])  # before the first, too
    assert doc["dropped"] == missing, (doc, numbers.tolist())
    assert doc["arrived_after_stop"] >= 0
    assert (doc["dropped_reason"] is None) == (missing == 0)
