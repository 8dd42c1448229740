"""Interoperability with the reference OpenIGTLink C++ library (issue 21).

The reference is Debian's ``libopenigtlink-dev`` and ``openigtlink-examples``
(library 1.11, header version 1; ``.ci/run`` installs them with apt). Once
per test session (module) the tests compile, with the system compiler
against that library:

- ``igtl_probe`` (``igtl_cpp/igtl_probe.cxx``), a small client written
  against ``igtl::ImageMessage``, ``TransformMessage``, ``StatusMessage``,
  ``GetStatusMessage``, ``Start/Stop/RTSTrackingDataMessage``: every message
  it receives is framed, CRC-checked (the library's ``Unpack(1)`` and
  ``crc64``) and decoded by the library;
- the packaged example programs ``ImagerClient``, ``ImagerServer`` and
  ``ReceiveClient``, unmodified, from their packaged sources and test images.

They check IMAGE out and CRC-checked TRANSFORM and STATUS back; the query and
start/stop semantics in listen and playback modes; a playback received by
the reference ``ReceiveClient`` (and the probe: geometry and bytes equal to
the file); ``record`` and ``demo --source`` fed by the reference
``ImagerServer``'s 2-D images; the reference ``ImagerClient``'s 100 2-D
images answered by 100 STATUS and the same connection then tracking a 3-D
volume and answering ``GET_STATUS``; the STATUS before a client whose body is
over the cap is dropped. The header-v2 path, which 1.11 lacks, is checked
against hand-written spec vectors in ``test_codec.py`` (pyigtl as a second
reader in ``test_interop.py``).

Each test records the messages exchanged with the reference code and its CRC
failures (``user_properties``); ``tests/conftest.py`` prints them at the end
of the run. Without the packages the tests skip with the reason
(``pytest -ra`` shows it).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import nrrd
import numpy as np
import pytest

import echoguide
from echoguide import io
from echoguide.stream.serve import TrackingServer
from pose_stub import StubPose

pytestmark = pytest.mark.slow  # compiles C++ and runs the reference programs and echoguide's CLI

WAIT_S = 180.0  # generous: every wait ends as soon as its condition holds (a first tracking may compile kernels)
WAIT_MS = int(WAIT_S * 1000)
F = np.diag([-1.0, -1.0, 1.0, 1.0])  # LPS <-> RAS
PROBE_SRC = Path(__file__).parent / "igtl_cpp" / "igtl_probe.cxx"
SRC_DIR = Path(echoguide.__file__).resolve().parent.parent
INSTALL_HINT = "apt-get install libopenigtlink-dev openigtlink-examples (.ci/run installs them)"


# ----------------------------------------------------------------------------------------- the reference
@dataclasses.dataclass(frozen=True)
class Reference:
    probe: str
    imager_client: str | None
    imager_server: str | None
    receive_client: str | None
    img_dir: str | None
    version: str


def _cmake_config():
    """Include and library folders from the OpenIGTLinkConfig.cmake the package ships (it has no .pc file)."""
    patterns = ["/usr/lib/openigtlink*/OpenIGTLinkConfig.cmake", "/usr/lib/*/openigtlink*/OpenIGTLinkConfig.cmake",
                "/usr/lib/cmake/OpenIGTLink*/OpenIGTLinkConfig.cmake", "/usr/local/lib/openigtlink*/OpenIGTLinkConfig.cmake",
                "/usr/local/lib/cmake/OpenIGTLink*/OpenIGTLinkConfig.cmake"]
    for pattern in patterns:
        for path in sorted(glob.glob(pattern)):
            text = Path(path).read_text(errors="replace")

            def field(name):
                m = re.search(rf'SET\(\s*{name}\s+"([^"]*)"', text, re.IGNORECASE)
                return m.group(1).split(";") if m else []
            inc, lib = field("OpenIGTLink_INCLUDE_DIRS"), field("OpenIGTLink_LIBRARY_DIRS")
            ver = ".".join(v[0] for v in (field("OpenIGTLink_VERSION_MAJOR"), field("OpenIGTLink_VERSION_MINOR"),
                                          field("OpenIGTLink_VERSION_PATCH")) if v)
            if inc and any(Path(d, "igtlImageMessage.h").exists() for d in inc):
                return inc, lib, ver, path
    return None


def _examples_dir():
    try:
        listing = subprocess.run(["dpkg", "-L", "openigtlink-examples"], capture_output=True, text=True,
                                 timeout=60).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        listing = []
    hits = [p for p in listing if p.endswith("/Imager/ImagerClient.cxx")]
    hits += glob.glob("/usr/share/doc/openigtlink-examples/examples/Imager/ImagerClient.cxx")
    return Path(hits[0]).parent.parent if hits else None


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Reference:
    """The probe and the example programs, compiled once per module (session) into a tmp folder."""
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler (g++) for the OpenIGTLink interop tests")
    cfg = _cmake_config()
    if cfg is None:
        pytest.skip(f"reference OpenIGTLink C++ library not found (no OpenIGTLinkConfig.cmake): {INSTALL_HINT}")
    inc, lib, version, _ = cfg
    out = tmp_path_factory.mktemp("igtl_cpp")
    flags = [f"-I{d}" for d in inc] + [f"-L{d}" for d in lib] + [f"-Wl,-rpath,{d}" for d in lib]
    examples = _examples_dir()
    jobs = {"probe": PROBE_SRC}
    if examples is not None:
        jobs.update(imager_client=examples / "Imager" / "ImagerClient.cxx",
                    imager_server=examples / "Imager" / "ImagerServer.cxx",
                    receive_client=examples / "Receiver" / "ReceiveClient.cxx")
    procs = {name: subprocess.Popen([cxx, "-O1", "-w", str(src), "-o", str(out / name), *flags, "-lOpenIGTLink",
                                     "-lpthread"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name, src in jobs.items()}
    built = {}
    for name, p in procs.items():
        log, _ = p.communicate(timeout=600)
        if p.returncode != 0:
            if name == "probe":
                pytest.skip(f"could not compile {PROBE_SRC.name} against OpenIGTLink {version}: {log[-500:]}")
            continue
        built[name] = str(out / name)
    img = examples / "Imager" / "img" if examples is not None else None
    return Reference(built["probe"], built.get("imager_client"), built.get("imager_server"),
                     built.get("receive_client"), str(img) if img is not None and img.is_dir() else None, version)


def _need(ref, *names):
    missing = [n for n in names if getattr(ref, n) is None]
    if missing:
        pytest.skip(f"the packaged OpenIGTLink example programs are missing ({', '.join(missing)}): {INSTALL_HINT}")


def _test_images(ref):
    """The packaged igtlTestImage1..5.raw as (1, 256, 256) uint8 arrays (what ImagerClient/ImagerServer send)."""
    return [np.fromfile(Path(ref.img_dir, f"igtlTestImage{i}.raw"), np.uint8)[:256 * 256].reshape(1, 256, 256)
            for i in range(1, 6)]


# ----------------------------------------------------------------------------------------------- helpers
def _report(record_property, messages, crc_failures):
    """Record the counts for the end-of-run table; ``crc_failures`` None: not countable from outside (the
    messages went to an echoguide command, whose reader drops a message with a bad CRC, uncounted here)."""
    record_property("igtl_cpp_messages", int(messages))
    record_property("igtl_cpp_crc_failures", None if crc_failures is None else int(crc_failures))
    crc = "not counted" if crc_failures is None else crc_failures
    print(f"reference OpenIGTLink C++: {messages} messages exchanged, CRC failures: {crc}")


def _run_probe(ref, port, lines, timeout=WAIT_S + 60):
    """Run ``igtl_probe connect`` with a script; return (exit status, received messages, summary, stderr)."""
    p = subprocess.run([ref.probe, "connect", "127.0.0.1", str(port)], input="\n".join(lines) + "\n",
                       capture_output=True, text=True, timeout=timeout)
    rows = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
    assert rows and "summary" in rows[-1], (p.returncode, p.stdout[-2000:], p.stderr[-2000:])
    return p.returncode, rows[:-1], rows[-1]["summary"], p.stderr


def _decode_file(ref, path):
    p = subprocess.run([ref.probe, "decode", str(path)], capture_output=True, text=True, timeout=WAIT_S)
    rows = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
    return p.returncode, rows[:-1], rows[-1]["summary"]


def _image_line(tmp_path, volume, *, device="Probe", coordinates="ras", name=None):
    """An ``image`` command sending ``volume`` (us frame = LPS) labelled RAS (x, y negated) or LPS.

    The wire fields are computed here with numpy, independently of echoguide's codec.
    """
    codes = {np.dtype(np.uint8): 3, np.dtype(np.uint16): 5, np.dtype(np.int16): 4, np.dtype(np.float32): 10}
    raw = tmp_path / (name or f"vol_{id(volume)}.raw")
    np.ascontiguousarray(volume.voxels).tofile(raw)
    w = (F if coordinates == "ras" else np.eye(4)) @ volume.us_from_ijk
    nz, ny, nx = volume.voxels.shape
    spacing = np.linalg.norm(w[:3, :3], axis=0)
    axes = w[:3, :3] / spacing
    centre = w @ np.array([(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2, 1.0])
    nums = [*spacing, *axes[:, 0], *axes[:, 1], *axes[:, 2], *centre[:3]]
    return (f"image {device} {raw} {nx} {ny} {nz} {codes[volume.voxels.dtype]} {1 if coordinates == 'ras' else 2} "
            + " ".join(repr(float(x)) for x in nums) + f" {volume.timestamp_s!r}")


def _ijk_to_ras(row):
    """The IJK -> world matrix of an IMAGE as the probe printed it (unit axes, spacing, image centre)."""
    m = np.array(row["matrix"], dtype=np.float64)
    a = m[:3, :3] * np.array(row["spacing"])
    out = np.eye(4)
    out[:3, :3] = a
    out[:3, 3] = m[:3, 3] - a @ ((np.array(row["dims"]) - 1) / 2)
    return out


def _simulated(n, *, dt_s=0.04, seed=1):
    from echoguide.sim import BeatingHeartScene

    scene = BeatingHeartScene(seed=seed)
    vols = []
    for k in range(n):
        v = scene.simulate(dt_s * k, k).volume
        vols.append(v.with_voxels(v.voxels, timestamp_s=1000.0 + dt_s * k))
    return vols




def _pose_at(p):
    m = np.eye(4)
    m[:3, 3] = p
    return m


class _StubInstrument:
    def update(self, volume):
        return StubPose(True, "tracking", us_from_instr=_pose_at([1.0, 2.0, 30.0]))


class _StubTarget:
    def update(self, volume, exclude=None):
        return StubPose(True, "tracking", us_from_target=_pose_at([-4.0, 5.0, 60.0]))


def _stub_trackers():
    return _StubInstrument(), _StubTarget()


class _Served:
    """A TrackingServer running in a thread (stopped and joined on exit)."""

    def __init__(self, **kw):
        self.server = TrackingServer("127.0.0.1", 0, **kw)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self.server

    def __exit__(self, *exc):
        self.server.stop()
        self.thread.join(WAIT_S)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC_DIR), os.environ.get("PYTHONPATH", "")]))
    return [sys.executable, "-m", "echoguide.cli", *args], env


def _check_common(rows, version=1):
    for r in rows:
        assert r["crc_ok"] and r["unpacked"], r
        assert r["version"] == version, r


# ------------------------------------------------------------------------------------------------- tests
def test_cpp_client_image_out_crc_checked_transforms_and_status_back(ref, tmp_path, record_property):
    """3-D IMAGEs from the reference library are tracked; the TRANSFORMs and STATUS pass its CRC check and
    equal in-process tracking of the same volumes (sent as RAS: the poses come back as RAS, the default)."""
    from echoguide.stream.serve import _default_trackers

    vols = _simulated(3)
    lines = []
    for k, v in enumerate(vols):
        lines += [_image_line(tmp_path, v, name=f"v{k}.raw"), f"until STATUS TrackingStatus {WAIT_MS}"]
    with _Served() as server:
        rc, rows, summary, err = _run_probe(ref, server.port, lines)
    assert rc == 0, err
    _check_common(rows)
    groups, current = [], {}
    for r in rows:  # the replies to one IMAGE: its TRANSFORMs, then its STATUS
        if r["type"] == "TRANSFORM":
            current[r["device"]] = np.array(r["matrix"])
        elif r["type"] == "STATUS":
            groups.append((r, current))
            current = {}
    assert len(groups) == 3
    itrack, ttrack = _default_trackers()
    for k, (v, (st, got)) in enumerate(zip(vols, groups)):
        ip = itrack.update(v)
        tp = ttrack.update(v, exclude=ip)
        assert st["device"] == "TrackingStatus" and f"frame={k}" in st["status"]
        assert st["code"] == (1 if ip.found and tp.found else 4)
        assert sorted(got) == sorted(d for d, pose in (("InstrumentToUS", ip), ("TargetToUS", tp)) if pose.found)
        for pose, device, attr in ((ip, "InstrumentToUS", "us_from_instr"), (tp, "TargetToUS", "us_from_target")):
            if pose.found:
                np.testing.assert_allclose(got[device], F @ getattr(pose, attr), atol=1e-3)  # float32 on the wire
    assert summary["crc_failures"] == 0 and summary["unpack_failures"] == 0
    _report(record_property, summary["sent"] + summary["received"], summary["crc_failures"])


def test_cpp_client_queries_in_listen_mode(ref, tmp_path, record_property):
    """GET_ before any IMAGE gets null bodies; STT_/STP_ get RTS_ with the query's name; per device."""
    vol = _simulated(1)[0]
    lines = [
        "query GET_STATUS -", "recv 1 30000",                   # nothing yet: a null-body STATUS
        "query GET_TRANS InstrumentToUS", "recv 1 30000",       # the library's GET_TRANS: a null TRANSFORM
        "query GET_IMAGE -", "recv 1 30000",                    # listen mode has no IMAGE to return
        "query STP_TDATA -", "recv 1 30000",                    # the library's STP_TDATA -> RTS_TDATA 0
        "query STT_TDATA -", "recv 1 30000",                    # and STT_TDATA (with its body)
        "query STP_TRANSFORM TargetToUS", "recv 1 30000",       # stop one device -> RTS_TRANSFOR 0
        "query STP_IMAGE -", "recv 1 30000",                    # not streamed in listen mode -> 1
        _image_line(tmp_path, vol), f"until STATUS TrackingStatus {WAIT_MS}",
        "query GET_STATUS TrackingStatus", "recv 1 30000",
        "query GET_TRANS -", "recv 1 30000",                    # only InstrumentToUS: TargetToUS was stopped
    ]
    with _Served(tracker_factory=_stub_trackers) as server:
        rc, rows, summary, err = _run_probe(ref, server.port, lines)
    assert rc == 0, err
    _check_common(rows)
    null_status, null_tr, null_img, rts_stp, rts_stt, rts_dev, rts_img = rows[:7]
    assert (null_status["type"], null_status["null_body"], null_status["device"]) == ("STATUS", True, "")
    assert (null_tr["type"], null_tr["null_body"], null_tr["device"]) == ("TRANSFORM", True, "InstrumentToUS")
    assert (null_img["type"], null_img["null_body"]) == ("IMAGE", True)
    assert (rts_stp["type"], rts_stp["rts_status"]) == ("RTS_TDATA", 0)
    assert (rts_stt["type"], rts_stt["rts_status"]) == ("RTS_TDATA", 0)
    assert (rts_dev["type"], rts_dev["device"], rts_dev["body_hex"]) == ("RTS_TRANSFOR", "TargetToUS", "00")
    assert (rts_img["type"], rts_img["body_hex"]) == ("RTS_IMAGE", "01")
    replies = rows[7:-2]
    assert [r["device"] for r in replies if r["type"] == "TRANSFORM"] == ["InstrumentToUS"]
    np.testing.assert_allclose(np.array(replies[0]["matrix"])[:3, 3], [-1.0, -2.0, 30.0], atol=1e-6)  # RAS
    got_status, got_tr = rows[-2:]
    assert got_status["type"] == "STATUS" and got_status["status"] == replies[-1]["status"]
    assert got_tr["type"] == "TRANSFORM" and got_tr["device"] == "InstrumentToUS"
    assert summary["crc_failures"] == 0
    _report(record_property, summary["sent"] + summary["received"], summary["crc_failures"])


def _write_recording(path, n, *, dt_s=0.04):
    vols = _simulated(n, dt_s=dt_s)
    io.write_sequence(path, vols)
    return vols


def test_cpp_client_queries_in_playback_mode(ref, tmp_path, record_property):
    """Playback answers GET_IMAGE with the newest frame and honours STP_IMAGE / STT_IMAGE for its client."""
    path = tmp_path / "rec.seq.nrrd"
    vols = _write_recording(path, 3)
    ras_from_ijk = F @ io.read_sequence(path).us_from_ijk
    lines = [
        f"until IMAGE Image {WAIT_MS}",
        "query STP_IMAGE Image", f"until RTS_IMAGE - {WAIT_MS}",
        f"until STATUS TrackingStatus {WAIT_MS}", f"until STATUS TrackingStatus {WAIT_MS}",
        f"until STATUS TrackingStatus {WAIT_MS}",                # three more frames played, no IMAGE among them
        "query GET_IMAGE Image", f"until IMAGE Image {WAIT_MS}",   # asked for: the newest frame played
        "query GET_STATUS -", f"until STATUS - {WAIT_MS}",
        "query STT_IMAGE -", f"until RTS_IMAGE - {WAIT_MS}", f"until IMAGE Image {WAIT_MS}",
    ]
    with _Served(source=str(path), loop=True, tracker_factory=_stub_trackers) as server:
        rc, rows, summary, err = _run_probe(ref, server.port, lines)
    assert rc == 0, err
    _check_common(rows)
    types = [r["type"] for r in rows]
    rts = [i for i, t in enumerate(types) if t == "RTS_IMAGE"]
    assert [rows[i]["body_hex"] for i in rts] == ["00", "00"] and rows[rts[0]]["device"] == "Image"
    # after the RTS_ of the STP_ the frame in flight may end (its STATUS), then three frames without IMAGE
    after = [i for i in range(rts[0], len(rows)) if types[i] == "STATUS"][:3]
    assert len(after) == 3 and "IMAGE" not in types[after[0]:after[2] + 1]
    assert types.index("IMAGE", after[2]) < rts[1]  # the answer to GET_IMAGE, before the STT_
    images = [r for r in rows if r["type"] == "IMAGE"]
    assert len(images) >= 3
    frames = [np.ascontiguousarray(v.voxels).tobytes() for v in vols]
    for img in images:
        assert img["dims"] == [128, 48, 204] and img["scalar_type"] == 3 and img["coordinate"] == 1  # RAS
        np.testing.assert_allclose(_ijk_to_ras(img), ras_from_ijk, atol=1e-4)
        assert img["voxel_bytes"] == len(frames[0])
    assert summary["crc_failures"] == 0
    _report(record_property, summary["sent"] + summary["received"], summary["crc_failures"])


def test_reference_receive_client_gets_the_playback(ref, tmp_path, record_property):
    """The unmodified ReceiveClient receives every played IMAGE, TRANSFORM and STATUS (it prints an IMAGE's
    fields only after its CRC check passed); the probe receives the same playback with its geometry and its
    bytes equal to the file."""
    _need(ref, "receive_client")
    path = tmp_path / "rec.seq.nrrd"
    vols = _write_recording(path, 5)
    rec = io.read_sequence(path)
    with _Served(source=str(path), tracker_factory=_stub_trackers) as server:
        p = subprocess.run([ref.receive_client, "127.0.0.1", str(server.port)], capture_output=True, text=True,
                           timeout=WAIT_S)
    log = p.stderr
    n = len(vols)
    assert log.count("Receiving IMAGE data type.") == n
    assert log.count("Device Name           : Image") == n  # printed only when Unpack(1) passed the CRC
    assert log.count("Dimensions            : (128, 48, 204)") == n
    assert log.count("Scalar Type           : 3") == n
    sp = [float(x) for x in re.search(r"Spacing\s+: \(([^)]*)\)", log).group(1).split(",")]
    np.testing.assert_allclose(sp, np.linalg.norm(rec.us_from_ijk[:3, :3], axis=0), rtol=1e-5)
    assert log.count("Receiving TRANSFORM data type.") == 2 * n
    assert log.count("========== STATUS ==========") == n  # likewise after the CRC check
    received_rc = 3 * n + n  # IMAGE, two TRANSFORMs and a STATUS per frame

    dump = tmp_path / "dump"
    dump.mkdir()
    with _Served(source=str(path), tracker_factory=_stub_trackers) as server:
        rc, rows, summary, err = _run_probe(ref, server.port, [f"eof {WAIT_MS} {dump}"])
    assert rc == 0, err
    _check_common(rows)
    images = [r for r in rows if r["type"] == "IMAGE"]
    assert len(images) == n
    for img, v in zip(images, rec.volumes):
        np.testing.assert_allclose(_ijk_to_ras(img), F @ rec.us_from_ijk, atol=1e-4)  # float32 on the wire
        assert Path(img["voxels_file"]).read_bytes() == np.ascontiguousarray(v.voxels).tobytes()
    assert [r["timestamp"] - images[0]["timestamp"] for r in images] == pytest.approx(
        list(rec.timestamps_s - rec.timestamps_s[0]), abs=1e-6)  # absolute times at the recorded offsets
    assert images[0]["timestamp"] > 1e9
    assert summary["crc_failures"] == 0
    _report(record_property, received_rc + summary["received"], summary["crc_failures"])


class _Relay:
    """A TCP relay in front of ``echoguide serve`` that keeps its upstream connection across two clients.

    The reference ImagerClient (which closes after its 100 images) is the first client; what the server
    sends back to it is forwarded to it and captured. Then :meth:`second` splices a second client (the probe)
    onto the *same* server connection.
    """

    def __init__(self, upstream_port):
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.up = socket.create_connection(("127.0.0.1", upstream_port))
        self.captured = bytearray()
        self.lock = threading.Lock()
        self.down = None
        self.first_done = threading.Event()
        threading.Thread(target=self._up_to_down, daemon=True).start()

    def _up_to_down(self):
        while True:
            try:
                data = self.up.recv(1 << 16)
            except OSError:
                return
            if not data:
                return
            with self.lock:
                if not self.first_done.is_set():
                    self.captured += data
                down = self.down
            if down is not None:
                try:
                    down.sendall(data)
                except OSError:
                    pass  # the first client may be gone already: its replies are in `captured`

    def _down_to_up(self, down):
        while True:
            try:
                data = down.recv(1 << 16)
            except OSError:
                data = b""
            if not data:
                return  # that client is gone; the server connection stays open
            try:
                self.up.sendall(data)
            except OSError:
                return  # the server side closed (the test is ending)

    def first(self):
        """Accept the first client and pump its bytes upstream until it disconnects."""
        self.listener.settimeout(WAIT_S)
        down, _ = self.listener.accept()
        with self.lock:
            self.down = down
        threading.Thread(target=self._down_to_up, args=(down,), daemon=True).start()

    def messages_captured(self):
        """How many whole messages the captured stream holds (framing from the headers' BODY_SIZE)."""
        with self.lock:
            data = bytes(self.captured)
        n = pos = 0
        while pos + 58 <= len(data):
            size = int.from_bytes(data[pos + 42:pos + 50], "big")
            if pos + 58 + size > len(data):
                break
            pos += 58 + size
            n += 1
        return n

    def second(self):
        """Stop capturing; accept the second client onto the same upstream connection."""
        self.first_done.set()
        self.listener.settimeout(WAIT_S)
        down, _ = self.listener.accept()
        with self.lock:
            self.down = down
        threading.Thread(target=self._down_to_up, args=(down,), daemon=True).start()

    def close(self):
        for s in (self.listener, self.up, self.down):
            if s is not None:
                s.close()


def _start_serve(*args):
    cmd, env = _cli("serve", "--port", "0", "--json", *args)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # "echoguide serve: listening on 127.0.0.1:PORT"
    m = re.search(r"listening on [\d.]+:(\d+)", line)
    assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc, int(m.group(1))


def _stop_serve(proc):
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=WAIT_S)
    stats = json.loads(out.strip().splitlines()[-1])
    return proc.returncode, stats, err


def test_reference_imager_client_100_slices_then_a_volume_on_the_same_connection(ref, tmp_path, record_property):
    """Must show (issue 21): the unmodified ImagerClient's 100 2-D images to ``echoguide serve`` get 100
    STATUS replies (code 12, UntrackableImage, CRC-checked by the library); the same server connection then
    tracks a 3-D volume (its STATUS says frame=100: the 101st IMAGE of that connection) and answers
    GET_STATUS."""
    _need(ref, "imager_client", "img_dir")
    proc, port = _start_serve()
    relay = None
    try:
        relay = _Relay(port)
        client = subprocess.Popen([ref.imager_client, "127.0.0.1", str(relay.port), "50", ref.img_dir],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        relay.first()
        out, err = client.communicate(timeout=WAIT_S)
        assert client.returncode == 0 and err.count("done.") == 100, err[-1000:]
        deadline = time.monotonic() + WAIT_S
        while relay.messages_captured() < 100 and time.monotonic() < deadline:
            time.sleep(0.05)  # a bounded wait for the replies still on their way (ends at 100)
        capture = tmp_path / "replies_to_imager_client.bin"
        with relay.lock:
            capture.write_bytes(bytes(relay.captured))
        # now the probe, spliced onto the same server connection: a 3-D volume, then GET_STATUS
        vol = _simulated(1)[0]
        lines = [_image_line(tmp_path, vol), f"until STATUS TrackingStatus {WAIT_MS}",
                 "query GET_STATUS TrackingStatus", "recv 1 30000"]
        result = {}
        t = threading.Thread(target=lambda: result.update(zip(("rc", "rows", "summary", "err"),
                                                              _run_probe(ref, relay.port, lines))))
        t.start()
        relay.second()
        t.join(WAIT_S + 120)
    finally:
        rc_serve, stats, serve_err = _stop_serve(proc)
        if relay is not None:
            relay.close()
    rc, rows, summary = _decode_file(ref, capture)
    assert rc == 0 and len(rows) == 100, (rc, len(rows))
    assert all(r["type"] == "STATUS" and r["code"] == 12 and r["error_name"] == "UntrackableImage"
               and "too small" in r["status"] and r["crc_ok"] and r["unpacked"] for r in rows), rows[:2]
    assert summary["crc_failures"] == 0 and summary["statuses"] == 100
    assert result["rc"] == 0, result["err"]
    _check_common(result["rows"])
    statuses = [r for r in result["rows"] if r["type"] == "STATUS"]
    tracked, answered = statuses[0], statuses[-1]
    assert tracked["code"] in (1, 4) and "frame=100" in tracked["status"], tracked  # tracked, same connection
    assert answered["status"] == tracked["status"] and len(statuses) == 2
    assert result["summary"]["crc_failures"] == 0
    assert rc_serve in (0, 130) and stats["untrackable_images"] == 100 and stats["volumes_tracked"] == 1, stats
    print(f"ImagerClient -> echoguide serve: 100 IMAGE, {summary['statuses']} STATUS back "
          f"(code 12), then on the same connection: {tracked['status']!r}, GET_STATUS answered; serve stats {stats}")
    _report(record_property, 100 + summary["received"] + result["summary"]["sent"] + result["summary"]["received"],
            summary["crc_failures"] + result["summary"]["crc_failures"])


def _imager_server(ref, port, fps=50):
    return subprocess.Popen([ref.imager_server, str(port), str(fps), ref.img_dir], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def _stop(proc):
    proc.kill()
    proc.wait(WAIT_S)


def test_record_fed_by_reference_imager_server(ref, tmp_path, record_property):
    """``echoguide record --track`` of the ImagerServer's 2-D images: voxels equal the packaged images, the
    geometry is the sender's (RAS, as Slicer reads the file), each frame marked not tracked."""
    _need(ref, "imager_server", "img_dir")
    port = _free_port()
    server = _imager_server(ref, port)
    out = tmp_path / "imager.seq.nrrd"
    try:
        cmd, env = _cli("record", "--source", f"igtl://127.0.0.1:{port}", "--out", str(out), "--frames", "20",
                        "--track", "--json")
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=WAIT_S)
    finally:
        _stop(server)
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads(p.stdout.strip().splitlines()[-1])
    assert result["frames"] == 20
    rec = io.read_sequence(out)
    images = _test_images(ref)
    seen = []
    for v in rec.volumes:
        assert v.voxels.shape == (1, 256, 256)
        idx = [k for k, im in enumerate(images) if np.array_equal(v.voxels, im)]
        assert len(idx) == 1  # the bytes are one of the packaged images, unchanged
        seen.append(idx[0])
    if result["dropped"] == 0:  # in the sender's order: image i % 5
        assert all((b - a) % 5 == 1 for a, b in zip(seen, seen[1:])), seen
    # the sender's geometry: unit axes (1,0,0), (0,-1,0), (0,0,1) (RAS), spacing (1, 1, 5), centre (0, 0, 0)
    ras_from_ijk = F @ rec.us_from_ijk  # what 3D Slicer makes of the file
    for i, j in ((0, 0), (255, 0), (0, 255), (17, 200)):
        np.testing.assert_allclose(ras_from_ijk @ [i, j, 0, 1], [i - 127.5, -(j - 127.5), 0.0, 1.0], atol=1e-9)
    h = nrrd.read_header(str(out))
    assert h["space"] == "left-posterior-superior"
    np.testing.assert_array_equal(h["space origin"], [127.5, -127.5, 0.0])
    assert all("too small" in f["not_tracked"] for f in rec.frames)
    _report(record_property, 20, None)  # 20 IMAGEs recorded, intact (CRC-checked by echoguide's reader)


def test_demo_source_fed_by_reference_imager_server(ref, tmp_path, record_property):
    """Must show (issue 21): ``echoguide demo --source igtl://`` against the ImagerServer runs to its
    duration without error and reports ``frames_untrackable``."""
    _need(ref, "imager_server", "img_dir")
    port = _free_port()
    server = _imager_server(ref, port)
    try:
        cmd, env = _cli("demo", "--source", f"igtl://127.0.0.1:{port}", "--headless", "--duration", "5", "--json")
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=WAIT_S + 300)
    finally:
        _stop(server)
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads(p.stdout.strip().splitlines()[-1])
    assert m["frames_untrackable"] > 0 and m["frames"] == 0, m
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    print(f"demo --source igtl:// (ImagerServer): frames_untrackable {m['frames_untrackable']}, frames {m['frames']}")
    _report(record_property, m["frames_untrackable"], None)


def test_cpp_client_over_the_body_cap_gets_a_status_before_the_drop(ref, tmp_path, record_property):
    """A client whose IMAGE body is over ``max_body_bytes`` reads, with the library, a STATUS saying why
    (code 11, MessageTooLarge, the sizes), then the connection closes."""
    vol = _simulated(1)[0]  # 1.25 MB of voxels
    with _Served(max_body_bytes=1 << 20) as server:
        rc, rows, summary, err = _run_probe(ref, server.port, [_image_line(tmp_path, vol), f"eof {WAIT_MS}"])
    assert rc == 0, err
    _check_common(rows)
    (st,) = rows
    assert st["type"] == "STATUS" and st["code"] == 11 and st["error_name"] == "MessageTooLarge"
    assert st["device"] == "Probe" and f"cap of {1 << 20} bytes" in st["status"]
    assert summary["crc_failures"] == 0
    _report(record_property, summary["sent"] + summary["received"], summary["crc_failures"])
