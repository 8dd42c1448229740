"""Tests for echoguide.io: NRRD / Slicer .seq.nrrd round trips, sidecars, atomicity, untrusted files."""

import gzip
import json
import os

import nrrd
import numpy as np
import pytest

from echoguide import io as eio
from echoguide import Volume
from echoguide.io import RecordingError

SPACING = np.array([0.547, 0.625, 0.392])
SHAPE = (5, 6, 7)  # (nz, ny, nx)
TIMES = [0.1, 1.0 / 3.0, 0.5 + 1e-9, 12345.678901234567, 1e-7 + 12345.7]


def oblique_affine():
    n = np.array([2.0, -1.0, 2.0]) / 3.0
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    a = 0.7
    R = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    A = np.eye(4)
    A[:3, :3] = R * SPACING
    A[:3, 3] = [-17.123456789, 0.1, 3.3]
    return A


def make_voxels(rng, dtype, shape=SHAPE):
    if dtype == np.float32:
        return rng.normal(size=shape).astype(np.float32) * np.float32(1e3)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=dtype)


def make_volumes(rng, dtype=np.uint8, n=len(TIMES)):
    A = oblique_affine()
    return [Volume(make_voxels(rng, dtype), A, timestamp_s=TIMES[t], frame_index=10 + 2 * t) for t in range(n)]


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def listdir(path):
    return sorted(os.listdir(path))


# --------------------------------------------------------------------------
# single volumes
# --------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["raw", "gzip"])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32, np.uint16, np.int16])
def test_volume_round_trip_is_exact(tmp_path, rng, dtype, compression):
    vol = Volume(make_voxels(rng, dtype), oblique_affine(), timestamp_s=1.0 / 3.0, frame_index=17)
    path = tmp_path / "vol.nrrd"
    eio.write_volume(path, vol, compression=compression)
    back = eio.read_volume(path)
    assert back.voxels.dtype == dtype
    np.testing.assert_array_equal(back.voxels, vol.voxels)
    assert back.voxels.tobytes() == vol.voxels.tobytes()  # bit-exact, including float32 payloads
    assert np.array_equal(back.us_from_ijk, vol.us_from_ijk)
    assert back.timestamp_s == 1.0 / 3.0
    assert back.frame_index == 17
    assert listdir(tmp_path) == ["vol.nrrd"]


def test_volume_file_reads_with_plain_pynrrd_in_nrrd_axis_order(tmp_path, rng):
    vol = Volume(make_voxels(rng, np.uint8), oblique_affine())
    path = tmp_path / "vol.nrrd"
    eio.write_volume(path, vol)
    data, header = nrrd.read(str(path))  # default Fortran order: (i, j, k)
    nz, ny, nx = SHAPE
    assert data.shape == (nx, ny, nz)
    np.testing.assert_array_equal(data, vol.voxels.transpose(2, 1, 0))
    assert data[6, 1, 3] == vol.voxels[3, 1, 6]
    np.testing.assert_array_equal(header["sizes"], [nx, ny, nz])
    for axis in range(3):  # row a of 'space directions' = column a of us_from_ijk
        assert np.array_equal(header["space directions"][axis], vol.us_from_ijk[:3, axis])
    assert np.array_equal(header["space origin"], vol.us_from_ijk[:3, 3])
    assert header["space"] == "left-posterior-superior"
    assert header["kinds"] == ["domain", "domain", "domain"]


def test_read_volume_converts_ras_space_to_lps(tmp_path):
    data = np.arange(24, dtype=np.uint8).reshape(2, 3, 4)
    header = {"space": "right-anterior-superior", "space directions": np.diag([0.5, 0.6, 0.7]),
              "space origin": np.array([1.0, 2.0, 3.0]), "kinds": ["domain"] * 3, "encoding": "raw"}
    path = tmp_path / "ras.nrrd"
    nrrd.write(str(path), data, header, index_order="C")
    # RAS diag(0.5, 0.6, 0.7) is LPS diag(-0.5, -0.6, 0.7): a 180-degree turn about z, still right-handed.
    vol = eio.read_volume(path)
    np.testing.assert_array_equal(vol.us_from_ijk[:3, :3], np.diag([-0.5, -0.6, 0.7]))
    np.testing.assert_array_equal(vol.origin_mm, [-1.0, -2.0, 3.0])
    np.testing.assert_array_equal(vol.voxels, data)
    assert vol.timestamp_s == 0.0 and vol.frame_index == 0


def test_write_volume_argument_errors(tmp_path, rng):
    vol = Volume(make_voxels(rng, np.uint8), np.eye(4))
    with pytest.raises(ValueError, match="compression must be one of"):
        eio.write_volume(tmp_path / "a.nrrd", vol, compression="bzip2")
    with pytest.raises(ValueError, match="path must end with '.nrrd'"):
        eio.write_volume(tmp_path / "a.nhdr", vol)
    with pytest.raises(TypeError, match="volume must be a Volume"):
        eio.write_volume(tmp_path / "a.nrrd", vol.voxels)
    assert listdir(tmp_path) == []


# --------------------------------------------------------------------------
# sequences
# --------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["raw", "gzip"])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_sequence_round_trip_is_exact(tmp_path, rng, dtype, compression):
    vols = make_volumes(rng, dtype)
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, vols, compression=compression)
    rec = eio.read_sequence(path)
    assert len(rec) == len(vols)
    assert np.array_equal(rec.us_from_ijk, vols[0].us_from_ijk)
    assert rec.timestamps_s.tolist() == TIMES  # exact floats
    assert rec.frame_indices.tolist() == [v.frame_index for v in vols]
    for got, want in zip(rec.volumes, vols):
        assert got.voxels.dtype == dtype
        assert got.voxels.tobytes() == want.voxels.tobytes()
        assert np.array_equal(got.us_from_ijk, want.us_from_ijk)
        assert got.timestamp_s == want.timestamp_s
    assert rec.frames is None and rec.metadata == {}
    assert listdir(tmp_path) == ["run.seq.json", "run.seq.nrrd"]


def test_sequence_file_has_slicer_layout(tmp_path, rng):
    vols = make_volumes(rng, np.uint8)
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, vols)
    data, header = nrrd.read(str(path))  # plain pynrrd, Fortran order
    nz, ny, nx = SHAPE
    assert data.shape == (nx, ny, nz, len(vols))
    np.testing.assert_array_equal(data[..., 2], vols[2].voxels.transpose(2, 1, 0))
    assert header["kinds"] == ["domain", "domain", "domain", "list"]
    assert header["labels"] == ["", "", "", "time"]
    assert header["units"] == ["", "", "", "s"]
    assert header["DataNodeClassName"] == "vtkMRMLScalarVolumeNode"
    assert header["axis 3 index type"] == "numeric"
    assert [float(t) for t in header["axis 3 index values"].split()] == TIMES
    directions = header["space directions"]
    assert directions.shape == (4, 3) and np.all(np.isnan(directions[3]))  # 'none' for the list axis
    for axis in range(3):
        assert np.array_equal(directions[axis], vols[0].us_from_ijk[:3, axis])
    text = path.read_bytes().split(b"\n\n", 1)[0].decode()
    assert ") none\n" in text


def test_read_sequence_accepts_legacy_list_first_layout(tmp_path, rng):
    frames = rng.integers(0, 255, size=(3,) + SHAPE, dtype=np.uint8)  # (n, nz, ny, nx)
    data = np.ascontiguousarray(np.moveaxis(frames, 0, -1))  # C-order (nz, ny, nx, n): sizes n nx ny nz
    A = oblique_affine()
    header = {
        "space": "left-posterior-superior",
        "kinds": ["list", "domain", "domain", "domain"],
        "space directions": np.vstack([np.full(3, np.nan), A[:3, :3].T]),
        "space origin": A[:3, 3], "encoding": "gzip",
        "axis 0 index type": "numeric", "axis 0 index values": "0 40 80",
        "units": ["ms", "", "", ""],
    }
    path = tmp_path / "old.seq.nrrd"
    nrrd.write(str(path), data, header, index_order="C")
    rec = eio.read_sequence(path)
    assert len(rec) == 3
    np.testing.assert_allclose(rec.timestamps_s, [0.0, 0.04, 0.08], rtol=1e-15)
    assert rec.frame_indices.tolist() == [0, 1, 2]
    assert np.array_equal(rec.us_from_ijk, A)
    for t in range(3):
        np.testing.assert_array_equal(rec.volumes[t].voxels, frames[t])
        assert rec.volumes[t].voxels.flags.c_contiguous


def test_write_sequence_validation_names_first_differing_frame(tmp_path, rng):
    vols = make_volumes(rng, np.uint8)
    path = tmp_path / "run.seq.nrrd"
    shape = list(vols)
    shape[3] = Volume(np.zeros((5, 6, 8), np.uint8), vols[0].us_from_ijk)
    with pytest.raises(ValueError, match=r"volumes\[3\] has shape \(5, 6, 8\)"):
        eio.write_sequence(path, shape)
    dtype = list(vols)
    dtype[2] = vols[2].with_voxels(vols[2].voxels.astype(np.float32))
    with pytest.raises(ValueError, match=r"volumes\[2\] has dtype float32"):
        eio.write_sequence(path, dtype)
    geometry = list(vols)
    moved = vols[0].us_from_ijk.copy()
    moved[0, 3] += 1e-9
    geometry[1] = Volume(vols[1].voxels, moved)
    geometry[4] = Volume(vols[4].voxels, moved)
    with pytest.raises(ValueError, match=r"volumes\[1\] has a different us_from_ijk"):
        eio.write_sequence(path, geometry)
    with pytest.raises(ValueError, match="at least one Volume"):
        eio.write_sequence(path, [])
    with pytest.raises(TypeError, match=r"volumes\[1\] must be a Volume"):
        eio.write_sequence(path, [vols[0], vols[1].voxels])
    with pytest.raises(ValueError, match="frames must have one entry per volume: got 2 frames for 5 volumes"):
        eio.write_sequence(path, vols, frames=[{}, {}])
    assert listdir(tmp_path) == []


# --------------------------------------------------------------------------
# sidecar
# --------------------------------------------------------------------------


def test_sidecar_path():
    assert eio.sidecar_path("a/foo.seq.nrrd") == "a/foo.seq.json"
    assert eio.sidecar_path("foo.nrrd") == "foo.json"


def test_sidecar_round_trip_with_numpy_values(tmp_path, rng):
    vols = make_volumes(rng, np.uint8, n=3)
    poses = [np.eye(4) + 0.1 * t for t in range(3)]
    frames = [{"us_from_instr": poses[t], "tip_mm": np.array([1.5, -2.0, 40.25]) * t,
               "visible": np.bool_(t != 1), "score": np.float32(0.75), "n": np.int64(t),
               "nested": {"pair": (np.float64(1 / 3), None)}} for t in range(3)]
    metadata = {"probe": "X7-2t", "bpm": np.int32(60), "spacing_mm": SPACING}
    path = tmp_path / "gt.seq.nrrd"
    eio.write_sequence(path, vols, frames=frames, metadata=metadata)
    rec = eio.read_sequence(path)
    assert rec.metadata == {"probe": "X7-2t", "bpm": 60, "spacing_mm": SPACING.tolist()}
    assert len(rec.frames) == 3
    for got, want, pose in zip(rec.frames, frames, poses):
        assert got["us_from_instr"] == pose.tolist()
        assert np.array_equal(np.array(got["us_from_instr"]), pose)  # exact floats
        assert got["tip_mm"] == want["tip_mm"].tolist()
        assert got["visible"] is bool(want["visible"])
        assert got["score"] == 0.75 and got["n"] == int(want["n"])
        assert got["nested"] == {"pair": [1 / 3, None]}
    doc = json.loads((tmp_path / "gt.seq.json").read_text())
    assert doc["format"] == "echoguide-recording" and doc["version"] == 1 and doc["n_frames"] == 3


def test_missing_sidecar_gives_no_frames(tmp_path, rng):
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, make_volumes(rng, n=2), frames=[{"a": 1}, {"a": 2}])
    os.remove(tmp_path / "run.seq.json")
    rec = eio.read_sequence(path)
    assert rec.frames is None and rec.metadata == {}


def test_sidecar_with_wrong_n_frames_is_an_error(tmp_path, rng):
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, make_volumes(rng, n=2))
    side = tmp_path / "run.seq.json"
    doc = json.loads(side.read_text())
    doc["n_frames"] = 3
    side.write_text(json.dumps(doc))
    with pytest.raises(RecordingError, match=r"run\.seq\.json: 'n_frames' is 3 but run\.seq\.nrrd has 2 frames"):
        eio.read_sequence(path)


def test_stale_sidecar_of_another_recording_is_detected(tmp_path, rng):
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, make_volumes(rng, n=2), frames=[{"a": 1}, {"a": 2}])
    stale = (tmp_path / "run.seq.json").read_bytes()
    eio.write_sequence(path, make_volumes(rng, n=2), frames=[{"a": 3}, {"a": 4}])
    (tmp_path / "run.seq.json").write_bytes(stale)
    with pytest.raises(RecordingError, match="belongs to another recording"):
        eio.read_sequence(path)


def test_corrupt_sidecar_is_an_error(tmp_path, rng):
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, make_volumes(rng, n=2))
    (tmp_path / "run.seq.json").write_text("{not json")
    with pytest.raises(RecordingError, match="invalid JSON"):
        eio.read_sequence(path)
    (tmp_path / "run.seq.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(RecordingError, match="not an echoguide recording sidecar"):
        eio.read_sequence(path)


def test_write_json_atomic_numpy_aware(tmp_path):
    path = tmp_path / "out.json"
    eio.write_json_atomic(path, {"a": np.arange(3), "b": np.float64(0.1), "c": [np.uint8(7)]})
    assert json.loads(path.read_text()) == {"a": [0, 1, 2], "b": 0.1, "c": [7]}
    with pytest.raises(TypeError, match=r"obj\['bad'\]: object is not JSON-serialisable"):
        eio.write_json_atomic(path, {"bad": object()})
    with pytest.raises(TypeError, match="dict keys must be str"):
        eio.write_json_atomic(path, {1: 2})
    assert json.loads(path.read_text())["b"] == 0.1  # old content survives
    assert listdir(tmp_path) == ["out.json"]


# --------------------------------------------------------------------------
# atomic writes
# --------------------------------------------------------------------------


def test_failure_mid_write_leaves_old_file_and_no_temp_files(tmp_path, rng, monkeypatch):
    path = tmp_path / "vol.nrrd"
    eio.write_volume(path, Volume(make_voxels(rng, np.uint8), np.eye(4)))
    before = path.read_bytes()

    def failing_write(fh, data, header, **kwargs):
        fh.write(b"NRRD0005\npartial garbage")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(nrrd, "write", failing_write)
    with pytest.raises(RuntimeError, match="disk on fire"):
        eio.write_volume(path, Volume(make_voxels(rng, np.uint8), np.eye(4)))
    assert path.read_bytes() == before
    assert listdir(tmp_path) == ["vol.nrrd"]


def test_failure_at_rename_leaves_old_recording(tmp_path, rng, monkeypatch):
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, make_volumes(rng, n=2), frames=[{"a": 1}, {"a": 2}])
    before = {name: (tmp_path / name).read_bytes() for name in listdir(tmp_path)}

    def failing_replace(src, dst):
        raise OSError("rename refused")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="rename refused"):
        eio.write_sequence(path, make_volumes(rng, n=3), frames=[{"a": 5}] * 3)
    monkeypatch.undo()
    assert {name: (tmp_path / name).read_bytes() for name in listdir(tmp_path)} == before
    assert eio.read_sequence(path).frames == [{"a": 1}, {"a": 2}]


def test_bad_frames_fail_before_anything_is_written(tmp_path, rng):
    path = tmp_path / "run.seq.nrrd"
    eio.write_sequence(path, make_volumes(rng, n=2))
    before = {name: (tmp_path / name).read_bytes() for name in listdir(tmp_path)}
    with pytest.raises(TypeError, match=r"frames\[1\]\['x'\]: set is not JSON-serialisable"):
        eio.write_sequence(path, make_volumes(rng, n=2), frames=[{"x": 1}, {"x": {1, 2}}])
    assert {name: (tmp_path / name).read_bytes() for name in listdir(tmp_path)} == before


# --------------------------------------------------------------------------
# untrusted files
# --------------------------------------------------------------------------


def test_recording_error_is_a_value_error():
    assert issubclass(RecordingError, ValueError)


@pytest.mark.parametrize("compression", ["raw", "gzip"])
@pytest.mark.parametrize("cut", [1, 3, 8])
def test_truncated_files_raise(tmp_path, rng, compression, cut):
    path = tmp_path / "vol.nrrd"
    eio.write_volume(path, Volume(make_voxels(rng, np.uint8, (20, 20, 20)), np.eye(4)), compression=compression)
    raw = path.read_bytes()
    path.write_bytes(raw[:-cut])
    with pytest.raises(RecordingError, match="truncated") as excinfo:
        eio.read_volume(path)
    assert str(path) in str(excinfo.value)
    seq = tmp_path / "run.seq.nrrd"
    eio.write_sequence(seq, make_volumes(rng, n=2), compression=compression)
    seq.write_bytes(seq.read_bytes()[:-cut])
    with pytest.raises(RecordingError, match="truncated"):
        eio.read_sequence(seq)


def test_extra_bytes_after_data_raise(tmp_path, rng):
    path = tmp_path / "vol.nrrd"
    eio.write_volume(path, Volume(make_voxels(rng, np.uint8), np.eye(4)))
    path.write_bytes(path.read_bytes() + b"\0\0")
    with pytest.raises(RecordingError, match="unexpected bytes after"):
        eio.read_volume(path)
    eio.write_volume(path, Volume(make_voxels(rng, np.uint8), np.eye(4)), compression="gzip")
    path.write_bytes(path.read_bytes() + b"junk")
    with pytest.raises(RecordingError):
        eio.read_volume(path)


@pytest.mark.parametrize("content", [
    b"",
    b"\x00\x01\x02garbage" * 100,
    os.urandom(4096),
    b"NRRD0005\ntype: uint8\ndimension: 3\n",  # header never terminated
    b"NRRD0005\ntype: uint8\ndimension: 3\nsizes: a b c\nencoding: raw\n\n\x00",
    b"NRRD0005\ntype: uint8\ndimension: 3\nsizes: 2 2\nencoding: raw\n\n\x00\x00\x00\x00",
    b"NRRD0005\ntype: uint8\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n\n" + b"\x00" * 8,  # no geometry
    b"NRRD0005\ntype: uint8\ndimension: 3\nsizes: 2 2 2\nencoding: raw\ndata file: /etc/passwd\n\n",
    b"NRRD0005\ntype: uint8\ndimension: 3\nsizes: 2 2 2\nencoding: gzip\nspace: left-posterior-superior\n"
    b"space directions: (1,0,0) (0,1,0) (0,0,1)\n\nnot gzip at all",
])
def test_garbage_files_raise(tmp_path, content):
    path = tmp_path / "bad.nrrd"
    path.write_bytes(content)
    with pytest.raises(RecordingError) as excinfo:
        eio.read_volume(path)
    assert str(path) in str(excinfo.value)
    with pytest.raises(RecordingError):
        eio.read_sequence(path)


def test_gzip_bomb_larger_than_header_raises(tmp_path):
    header = (b"NRRD0005\ntype: uint8\ndimension: 3\nsizes: 2 2 2\nencoding: gzip\n"
              b"space: left-posterior-superior\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n\n")
    path = tmp_path / "bomb.nrrd"
    path.write_bytes(header + gzip.compress(b"\0" * 10_000_000))
    with pytest.raises(RecordingError, match="more than the 8 bytes"):
        eio.read_volume(path)


def test_oversized_header_raises_before_allocating(tmp_path):
    path = tmp_path / "huge.nrrd"
    path.write_bytes(b"NRRD0005\ntype: float\ndimension: 3\nsizes: 10000 10000 10000\nendian: little\n"
                     b"encoding: raw\nspace: left-posterior-superior\n"
                     b"space directions: (1,0,0) (0,1,0) (0,0,1)\n\n\x00\x00\x00\x00")
    with pytest.raises(RecordingError, match=r"10{12} voxels .* max_voxels=2147483648"):
        eio.read_volume(path)
    # Under the cap but far larger than the file: rejected by the raw size check, not by allocating 4 GiB.
    path.write_bytes(path.read_bytes().replace(b"10000 10000 10000", b"1024 1024 1024"))
    with pytest.raises(RecordingError, match="truncated"):
        eio.read_volume(path)
    with pytest.raises(RecordingError, match="max_voxels=1000"):
        eio.read_volume(path, max_voxels=1000)


def test_unsupported_dtype_and_dimension(tmp_path, rng):
    path = tmp_path / "int32.nrrd"
    nrrd.write(str(path), np.zeros((2, 2, 2), np.int32), {"encoding": "raw"}, index_order="C")
    with pytest.raises(RecordingError, match="unsupported voxel type 'int32'"):
        eio.read_volume(path)
    seq = tmp_path / "run.seq.nrrd"
    eio.write_sequence(seq, make_volumes(rng, n=2))
    with pytest.raises(RecordingError, match="expected a 3-D volume, got dimension 4"):
        eio.read_volume(seq)
    vol = tmp_path / "vol.nrrd"
    eio.write_volume(vol, make_volumes(rng, n=1)[0])
    with pytest.raises(RecordingError, match="expected a 4-D sequence"):
        eio.read_sequence(vol)


def test_non_finite_float_voxels_in_file_raise(tmp_path):
    data = np.zeros((2, 2, 2), np.float32)
    data[1, 1, 1] = np.nan
    path = tmp_path / "nan.nrrd"
    nrrd.write(str(path), data, {"encoding": "raw", "space": "left-posterior-superior",
                                 "space directions": np.eye(3)}, index_order="C")
    with pytest.raises(RecordingError, match="must all be finite"):
        eio.read_volume(path)


def test_big_endian_file_is_read_into_native_order(tmp_path):
    data = np.arange(24, dtype=">u2").reshape(2, 3, 4)
    path = tmp_path / "be.nrrd"
    nrrd.write(str(path), data, {"encoding": "raw", "space": "left-posterior-superior",
                                 "space directions": np.eye(3)}, index_order="C")
    vol = eio.read_volume(path)
    assert vol.voxels.dtype == np.uint16 and vol.voxels.dtype.isnative
    np.testing.assert_array_equal(vol.voxels, np.arange(24).reshape(2, 3, 4))


def test_missing_file_is_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        eio.read_volume(tmp_path / "nope.nrrd")
