"""One coordinate convention end to end (issue 21, item 6).

The us frame is an LPS world: recordings hold it as their LPS space, the wire
carries RAS numbers labelled RAS (default) or LPS numbers labelled LPS, and a
received IMAGE is read by its label. 3D Slicer is modelled by what it
provably does: a NRRD's ``left-posterior-superior`` space is shown as RAS
with x and y negated, and an OpenIGTLink IMAGE's matrix is taken as RAS
whatever its coordinate field says (``igtlioImageConverter``).
"""

from __future__ import annotations

import threading

import nrrd
import numpy as np
import pytest

from echoguide import io
from echoguide.stream import codec as c
from echoguide.stream.recorder import record_source
from echoguide.stream.serve import TrackingServer
from echoguide.stream.sources import open_source
from echoguide.stream.transport import IgtlClient

from inbox_support import WAIT_S, Inbox
from pose_stub import StubPose

pyigtl = pytest.importorskip("pyigtl")

F = np.diag([-1.0, -1.0, 1.0, 1.0])  # LPS <-> RAS




class _FixedInstrument:
    """Finds the instrument tip at one us (LPS) point, whatever the volume."""

    def __init__(self, tip_us):
        self.m = np.eye(4)
        self.m[:3, 3] = tip_us

    def update(self, volume):
        return StubPose(True, "tracking", us_from_instr=self.m)


class _NoTarget:
    def update(self, volume, exclude=None):
        return StubPose(False, "lost")


def _slicer_ras_from_ijk_of_file(path):
    """IJK -> RAS as 3D Slicer builds it from a NRRD header (LPS space: x and y negated)."""
    h = nrrd.read_header(str(path))
    assert h["space"] == "left-posterior-superior"
    m = np.eye(4)
    m[:3, :3] = np.asarray(h["space directions"][:3], dtype=np.float64).T
    m[:3, 3] = h["space origin"]
    return F @ m


def _record(path, n, send):
    """Record ``n`` volumes from a listening source while ``send(client, k)`` sends volume ``k``.

    Each volume is sent once the one before it was recorded, so none is
    replaced in the source's newest-value slot.
    """
    cond = threading.Condition()
    done = [0]

    def progress(k):
        with cond:
            done[0] = k
            cond.notify_all()

    src = open_source("igtl://127.0.0.1:0?listen")
    result = {}
    th = threading.Thread(target=lambda: result.update(record_source(src, str(path), n_frames=n,
                                                                     progress=progress)), daemon=True)
    th.start()
    cl = IgtlClient("127.0.0.1", src.port)
    try:
        assert cl.wait_connected(WAIT_S)
        for k in range(n):
            send(cl, k)
            with cond:
                assert cond.wait_for(lambda: done[0] > k, WAIT_S), f"volume {k} not recorded"
        th.join(WAIT_S)
        assert not th.is_alive()
    finally:
        cl.close()
        src.close()
    assert result["frames"] == n
    return result


def _axis_matrix(corner, spacing):
    m = np.diag([*spacing, 1.0])
    m[:3, 3] = corner
    return m


@pytest.mark.parametrize("space", ["ras", "lps"])
def test_record_keeps_the_senders_geometry_exactly(tmp_path, space):
    """An RAS sender's corner RAS (10, 20, 30) is recorded as LPS (-10, -20, 30); an LPS one as it is.

    The sender is pyigtl (an independent writer of the wire geometry); the
    numbers are exact in float32, so the file must hold them exactly.
    """
    vox = np.arange(6 * 5 * 4, dtype=np.uint8).reshape(6, 5, 4)
    m = _axis_matrix([10.0, 20.0, 30.0], [0.5, 0.25, 2.0])

    def send(cl, k):
        data = pyigtl.ImageMessage(vox, ijk_to_world_matrix=m, world_coordinate_system=space, timestamp=5.0 + k,
                                   device_name="Scanner").pack()
        cl.connection.send([data])

    path = tmp_path / f"{space}.seq.nrrd"
    _record(path, 2, send)
    h = nrrd.read_header(str(path))
    assert h["space"] == "left-posterior-superior"
    lps = F @ m if space == "ras" else m  # the same points, as LPS numbers
    np.testing.assert_array_equal(h["space origin"], lps[:3, 3])
    if space == "ras":
        np.testing.assert_array_equal(h["space origin"], [-10.0, -20.0, 30.0])
    np.testing.assert_array_equal(np.asarray(h["space directions"][:3], dtype=float), lps[:3, :3].T)
    # and 3D Slicer, loading the file, puts voxel (0, 0, 0) where the sender said it is
    ras = _slicer_ras_from_ijk_of_file(path)
    np.testing.assert_array_equal(ras, m if space == "ras" else F @ m)
    rec = io.read_sequence(path)
    np.testing.assert_array_equal(rec.volumes[0].voxels, vox)


def test_record_keeps_an_oblique_ras_senders_geometry(tmp_path):
    t = np.deg2rad(25.0)
    m = np.eye(4)
    m[:3, :3] = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]]) \
        @ np.diag([0.55, 0.625, 0.39])
    m[:3, 3] = [-35.0, -15.0, 0.2]
    vox = np.zeros((5, 6, 7), np.uint8)

    def send(cl, k):
        cl.connection.send([pyigtl.ImageMessage(vox, ijk_to_world_matrix=m, world_coordinate_system="ras",
                                                timestamp=1.0 + k, device_name="Scanner").pack()])

    path = tmp_path / "oblique.seq.nrrd"
    _record(path, 1, send)
    np.testing.assert_allclose(_slicer_ras_from_ijk_of_file(path), m, atol=1e-5)  # float32 on the wire


def _simulated(n, dt_s=0.3):
    from echoguide.sim import BeatingHeartScene

    scene = BeatingHeartScene(seed=3)
    out = []
    for k in range(n):
        v = scene.simulate(dt_s * k, k).volume
        out.append(v.with_voxels(v.voxels, timestamp_s=100.0 + dt_s * k))
    return out


def _play_and_record(src_path, out_path, n, coordinates="ras"):
    """``serve --source src_path`` (real-time pacing) recorded by ``record --source igtl://...``."""
    server = TrackingServer("127.0.0.1", 0, source=str(src_path), coordinates=coordinates,
                            tracker_factory=lambda: (_FixedInstrument([0.0, 0.0, 30.0]), _NoTarget()))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        src = open_source(f"igtl://127.0.0.1:{server.port}")
        try:
            result = record_source(src, str(out_path), n_frames=n)
        finally:
            src.close()
    finally:
        server.stop()
        th.join(WAIT_S)
    return result


@pytest.mark.parametrize("sender", ["ras", "lps"])
def test_round_trip_simulate_record_play_record_is_identical(tmp_path, sender):
    """Simulate, record over OpenIGTLink, play back, record again: identical voxels, origin and directions."""
    vols = _simulated(4)
    first, second = tmp_path / "first.seq.nrrd", tmp_path / "second.seq.nrrd"
    _record(first, len(vols), lambda cl, k: cl.send(c.volume_to_image(vols[k], coordinates=sender)))
    out = _play_and_record(first, second, len(vols))
    assert out["frames"] == len(vols) and out["dropped"] == 0
    h1, h2 = nrrd.read_header(str(first)), nrrd.read_header(str(second))
    for key in ("space", "sizes", "type", "kinds"):
        assert list(np.atleast_1d(h1[key])) == list(np.atleast_1d(h2[key])), key
    np.testing.assert_array_equal(h1["space origin"], h2["space origin"])
    d1, d2 = (np.asarray(h["space directions"][:3], dtype=float) for h in (h1, h2))
    np.testing.assert_array_equal(d1, d2)
    with open(first, "rb") as f1, open(second, "rb") as f2:  # the same header lines, character for character
        lines = [[ln for ln in f.read(4096).split(b"\n\n", 1)[0].split(b"\n")
                  if ln.startswith((b"space origin:", b"space directions:"))] for f in (f1, f2)]
    assert lines[0] == lines[1] and len(lines[0]) == 2
    r1, r2 = io.read_sequence(first), io.read_sequence(second)
    for a, b, v in zip(r1.volumes, r2.volumes, vols):
        np.testing.assert_array_equal(a.voxels, b.voxels)
        np.testing.assert_array_equal(a.voxels, v.voxels)
    # and the first file is the simulated us frame, to float32 wire precision
    np.testing.assert_allclose(r1.us_from_ijk, vols[0].us_from_ijk, atol=2e-5)


def test_recording_playback_and_live_stream_land_in_one_place_in_slicer(tmp_path):
    """The live IMAGEs (RAS), the recording loaded from disk and its playback: one IJK -> RAS in Slicer.

    And the played poses land on the played volume: the tip TRANSFORM, read
    as RAS, falls on the voxel the us tip is in.
    """
    vols = _simulated(2)
    live = [c.decode(c.encode(c.volume_to_image(v))) for v in vols]  # echoguide's live stream, as sent
    first = tmp_path / "live.seq.nrrd"
    _record(first, len(vols), lambda cl, k: cl.send(live[k]))
    from_disk = _slicer_ras_from_ijk_of_file(first)
    np.testing.assert_allclose(from_disk, live[0].ijk_to_world, atol=1e-12)  # Slicer reads the live matrix as RAS

    tip_us = np.array([3.0, -4.0, 40.0])
    inbox = Inbox()
    server = TrackingServer("127.0.0.1", 0, source=str(first),
                            tracker_factory=lambda: (_FixedInstrument(tip_us), _NoTarget()))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    cl = IgtlClient("127.0.0.1", server.port, on_message=inbox)
    try:
        image = inbox.wait_for(lambda m: isinstance(m, c.ImageMessage))
        tip = inbox.wait_for(lambda m: isinstance(m, c.TransformMessage) and m.device_name == "InstrumentToUS")
    finally:
        cl.close()
        server.stop()
        th.join(WAIT_S)
    assert image is not None and tip is not None
    assert image.coordinate_system == "ras"
    np.testing.assert_allclose(image.ijk_to_world, from_disk, atol=1e-5)  # playback = file = live
    ijk_slicer = np.linalg.solve(image.ijk_to_world, [*tip.matrix[:3, 3], 1.0])[:3]
    ijk_us = vols[0].ijk_from_us_points(tip_us)
    np.testing.assert_allclose(ijk_slicer, ijk_us, atol=1e-3)
