"""Read and write volumes and recordings as NRRD and 3D Slicer ``.seq.nrrd``.

Headers are parsed and written with pynrrd; this module adds the geometry
mapping, validation of untrusted files, bounded data decoding and atomic
writes.

Single volumes (``.nrrd``)
--------------------------
A 3-D NRRD with ``space: left-posterior-superior``, ``kinds: domain domain
domain``, ``sizes: nx ny nz`` and, per NRRD axis (i, j, k), the ``space
directions`` row equal to the corresponding *column* of ``us_from_ijk``;
``space origin`` is its translation column. Doubles are written with 17
significant digits, so the affine reads back bit-exactly. The voxel array
``(nz, ny, nx)`` in C order is exactly NRRD's order (i fastest). The us frame
is written as the NRRD space unchanged: 3D Slicer therefore treats us
coordinates as LPS and displays them in its RAS convention (x and y negated).
``timestamp_s`` and ``frame_index`` are custom fields
``echoguide_timestamp_s:=`` and ``echoguide_frame_index:=``.

Recordings (``.seq.nrrd`` + ``.seq.json``)
------------------------------------------
The layout is the one current 3D Slicer writes for a volume sequence
(``vtkMRMLVolumeSequenceStorageNode`` / ``vtkITKImageSequenceWriter``,
checked against Slicer's ``Docs/developer_guide/modules/sequences.md`` and
storage node source, and the Slicer forum announcement of ITK-based N-D NRRD
IO): a 4-D NRRD with the *list axis last*::

    dimension: 4
    sizes: nx ny nz n
    space directions: (..i..) (..j..) (..k..) none
    kinds: domain domain domain list
    labels: "" "" "" "time"
    units: "" "" "" "s"
    DataNodeClassName:=vtkMRMLScalarVolumeNode
    axis 3 index type:=numeric
    axis 3 index values:=t0 t1 ... (seconds, 17 significant digits)

plus ``echoguide_frame_indices:=`` and ``echoguide_recording_id:=``. Slicer
stores the index name and unit in the standard ``labels``/``units`` fields
(there are no ``axis N quantity``/``axis N unit`` custom fields in Slicer).
List-last was chosen because it is what Slicer >= 5.x writes (older
Sequences-extension files put the list axis first, ``axis 0 index ...``;
Slicer reads both, and so does :func:`read_sequence`) and because each frame
is then one contiguous block of the payload, i.e. the C-order array is
``(n, nz, ny, nx)`` and frames are zero-copy views.

Per-frame ground truth and recording metadata go into a JSON sidecar next to
the recording (``foo.seq.nrrd`` -> ``foo.seq.json``)::

    {"format": "echoguide-recording", "version": 1, "recording_id": "...",
     "n_frames": n, "metadata": {...}, "frames": [{...}, ...] or null}

The sidecar is always written by :func:`write_sequence` (so a stale sidecar
of an older recording cannot survive next to a new one) and carries the same
``recording_id`` as the NRRD header; a mismatch is reported on read. Python's
``json`` writes non-finite floats as ``NaN``/``Infinity`` tokens.

Safety
------
All writes go to a temporary file in the target directory, are fsync'ed and
then ``os.replace``'d over the target: on any error the temporary file is
removed and an existing target is left untouched.

Reading treats the file as untrusted: the magic line and header size are
checked first, the header's sizes are checked against ``max_voxels`` and (for
raw encoding) against the actual file size before anything is allocated, only
the dtypes a :class:`~echoguide.volume.Volume` accepts are read, and gzip data
is decompressed with a bound and must end exactly at the gzip trailer. Any
problem raises :class:`RecordingError` naming the file; a partially read
volume is never returned. Only attached-data NRRDs (``.nrrd``, no
``data file``) with raw or gzip encoding are read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import numbers
import os
import secrets
import urllib.parse
import uuid
import zlib

import nrrd
import numpy as np

from echoguide.volume import FieldOfView, Volume

logger = logging.getLogger(__name__)

__all__ = [
    "RecordingError",
    "Recording",
    "DEFAULT_MAX_VOXELS",
    "write_volume",
    "read_volume",
    "write_sequence",
    "read_sequence",
    "sidecar_path",
    "write_json_atomic",
]

#: Default cap on the total number of voxels a file may declare.
DEFAULT_MAX_VOXELS = 2**31

SIDECAR_FORMAT = "echoguide-recording"
SIDECAR_VERSION = 1

_MAX_HEADER_BYTES = 16 * 2**20
_CHUNK_BYTES = 2**20
_GZIP_LEVEL = 6
_COMPRESSIONS = ("raw", "gzip")
_LPS = "left-posterior-superior"
_TIMESTAMP_KEY = "echoguide_timestamp_s"
_FRAME_INDEX_KEY = "echoguide_frame_index"
_FOV_KEY = "echoguide_field_of_view"  # JSON of FieldOfView.to_dict(), where the volume knows its field of view
_FRAME_INDICES_KEY = "echoguide_frame_indices"
_RECORDING_ID_KEY = "echoguide_recording_id"
_SPATIAL_KINDS = {"domain", "space"}

# NRRD type names (as pynrrd and teem spell them) for the dtypes a Volume accepts.
_NRRD_TYPES = {
    **dict.fromkeys(["uchar", "unsigned char", "uint8", "uint8_t"], "u1"),
    **dict.fromkeys(["ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"], "u2"),
    **dict.fromkeys(["short", "short int", "signed short", "signed short int", "int16", "int16_t"], "i2"),
    "float": "f4",
}

# Sign flips that take a NRRD space's coordinates to LPS (= the us frame as written).
_SPACE_TO_LPS = {
    "left-posterior-superior": (1.0, 1.0, 1.0),
    "right-anterior-superior": (-1.0, -1.0, 1.0),
    "3d-right-handed": (1.0, 1.0, 1.0),
}

_TIME_UNIT_SCALE = {"": 1.0, "s": 1.0, "sec": 1.0, "second": 1.0, "seconds": 1.0, "ms": 1e-3}


class RecordingError(ValueError):
    """A volume or recording file is corrupt, truncated, too large or unsupported."""


def _fail(path, problem):
    return RecordingError(f"{path}: {problem}")


# ==========================================================================
# Recording
# ==========================================================================


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Recording:
    """A sequence of volumes sharing one geometry, with optional ground truth.

    Parameters
    ----------
    volumes : tuple of Volume
        The frames, in file order; all share shape, dtype and ``us_from_ijk``.
    timestamps_s : (n,) ndarray of float64
        Acquisition times, equal to ``[v.timestamp_s for v in volumes]``.
    us_from_ijk : (4, 4) ndarray of float64
        The common voxel-to-us affine.
    frames : list of dict or None
        Per-frame JSON data from the sidecar (ground truth, poses), one dict
        per volume, or None when there is no sidecar or it has no frames.
    metadata : dict
        Recording-level JSON metadata from the sidecar (``{}`` if none).
    """

    volumes: tuple
    timestamps_s: np.ndarray
    us_from_ijk: np.ndarray
    frames: list | None = None
    metadata: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        volumes = tuple(self.volumes)
        if not volumes:
            raise ValueError("volumes must contain at least one Volume")
        for i, vol in enumerate(volumes):
            if not isinstance(vol, Volume):
                raise TypeError(f"volumes[{i}] must be a Volume, got {type(vol).__name__}")
        times = np.array(self.timestamps_s, dtype=np.float64)
        expected = np.array([v.timestamp_s for v in volumes])
        if times.shape != expected.shape or not np.array_equal(times, expected):
            raise ValueError("timestamps_s must equal the volumes' timestamp_s values")
        affine = np.array(self.us_from_ijk, dtype=np.float64)
        if affine.shape != (4, 4) or not np.array_equal(affine, volumes[0].us_from_ijk):
            raise ValueError("us_from_ijk must equal the volumes' common us_from_ijk")
        if self.frames is not None:
            if not isinstance(self.frames, list) or len(self.frames) != len(volumes):
                raise ValueError(f"frames must be None or a list of {len(volumes)} dicts")
        if not isinstance(self.metadata, dict):
            raise TypeError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        times.flags.writeable = False
        affine.flags.writeable = False
        object.__setattr__(self, "volumes", volumes)
        object.__setattr__(self, "timestamps_s", times)
        object.__setattr__(self, "us_from_ijk", affine)

    def __len__(self):
        return len(self.volumes)

    def __repr__(self):
        return (f"Recording(n_frames={len(self)}, shape_xyz={self.volumes[0].shape_xyz}, "
                f"dtype={self.volumes[0].voxels.dtype}, frames={'yes' if self.frames is not None else 'None'}, "
                f"metadata_keys={sorted(self.metadata)})")

    @property
    def frame_indices(self):
        """(n,) ndarray of int64: the volumes' ``frame_index`` values."""
        return np.array([v.frame_index for v in self.volumes], dtype=np.int64)


# ==========================================================================
# public API: writing
# ==========================================================================


def write_volume(path, volume, *, compression="raw"):
    """Write one Volume to a ``.nrrd`` file, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Target file; must end with ``.nrrd``. Replaced atomically if present.
    volume : Volume
        The volume; geometry, timestamp and frame index are preserved exactly.
    compression : {"raw", "gzip"}, optional
        NRRD encoding of the voxel data.
    """
    path = _check_write_path(path)
    _check_compression(compression)
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a Volume, got {type(volume).__name__}")
    header = _geometry_header(volume.us_from_ijk, compression, list_axis=False)
    header[_TIMESTAMP_KEY] = repr(volume.timestamp_s)
    header[_FRAME_INDEX_KEY] = str(volume.frame_index)
    if volume.field_of_view is not None:
        header[_FOV_KEY] = json.dumps(volume.field_of_view.to_dict(), separators=(",", ":"))
    with _atomic_output(path) as fh:
        _write_nrrd(fh, volume.voxels, header)
    logger.debug("wrote volume %s (%s, %s)", path, volume.shape_xyz, compression)


def write_sequence(path, volumes, *, frames=None, metadata=None, compression="raw"):
    """Write volumes as a 3D Slicer ``.seq.nrrd`` plus a JSON sidecar, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Target file, e.g. ``run1.seq.nrrd`` (must end with ``.nrrd``). The
        sidecar goes to :func:`sidecar_path` (``run1.seq.json``).
    volumes : sequence of Volume
        At least one; all must share shape, dtype and ``us_from_ijk``
        exactly. Timestamps should increase (Slicer indexes frames by time);
        a warning is logged otherwise.
    frames : sequence of dict, optional
        Per-frame JSON-able data (ground truth, poses), one per volume.
        numpy arrays and scalars are converted to lists and Python numbers.
    metadata : dict, optional
        Recording-level JSON-able metadata.
    compression : {"raw", "gzip"}, optional
        NRRD encoding of the voxel data.

    Raises
    ------
    TypeError, ValueError
        On invalid input (e.g. the first volume whose geometry differs, or a
        ``frames`` length that is not the number of volumes). Nothing is
        written in that case.

    Notes
    -----
    The two files are each replaced atomically, NRRD first. If the process
    dies in between, the old sidecar's ``recording_id`` no longer matches and
    :func:`read_sequence` reports it. Writing holds the stacked voxel array
    plus pynrrd's serialised copy in memory (about twice the recording size).
    """
    path = _check_write_path(path)
    _check_compression(compression)
    vols = _check_volumes(volumes)
    frames_json = _check_frames(frames, len(vols))
    metadata_json = _check_metadata(metadata)
    recording_id = uuid.uuid4().hex
    sidecar_text = _dumps_json({
        "format": SIDECAR_FORMAT,
        "version": SIDECAR_VERSION,
        "recording_id": recording_id,
        "n_frames": len(vols),
        "metadata": metadata_json,
        "frames": frames_json,
    })
    times = [v.timestamp_s for v in vols]
    if any(b <= a for a, b in zip(times, times[1:])):
        logger.warning("%s: timestamps are not strictly increasing; Slicer may merge frames with equal times", path)

    header = _geometry_header(vols[0].us_from_ijk, compression, list_axis=True)
    header["labels"] = ["", "", "", "time"]
    header["units"] = ["", "", "", "s"]
    header["DataNodeClassName"] = "vtkMRMLScalarVolumeNode"
    header["axis 3 index type"] = "numeric"
    header["axis 3 index values"] = " ".join(repr(t) for t in times)
    header[_FRAME_INDICES_KEY] = " ".join(str(v.frame_index) for v in vols)
    header[_RECORDING_ID_KEY] = recording_id
    if vols[0].field_of_view is not None:
        header[_FOV_KEY] = json.dumps(vols[0].field_of_view.to_dict(), separators=(",", ":"))
    data = np.stack([v.voxels for v in vols])  # (n, nz, ny, nx): NRRD sizes nx ny nz n
    with _atomic_output(path) as fh:
        _write_nrrd(fh, data, header)
    del data
    _write_text_atomic(sidecar_path(path), sidecar_text)
    logger.debug("wrote sequence %s (%d frames, %s)", path, len(vols), compression)


def write_json_atomic(path, obj, *, indent=2):
    """Write a JSON document atomically, converting numpy values.

    Parameters
    ----------
    path : str or os.PathLike
        Target file; replaced atomically if present.
    obj : object
        JSON-able data; numpy arrays become (nested) lists, numpy scalars
        Python numbers, tuples lists. Dict keys must be strings.
    indent : int or None, optional
        Passed to :func:`json.dumps`.

    Raises
    ------
    TypeError
        If ``obj`` contains something that is not JSON-able (the message gives
        its location).
    """
    text = _dumps_json(_to_jsonable(obj, "obj"), indent=indent)
    _write_text_atomic(os.fspath(path), text)


def sidecar_path(path):
    """Path of the JSON sidecar of a recording: ``foo.seq.nrrd`` -> ``foo.seq.json``.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    str
    """
    path = os.fspath(path)
    root, ext = os.path.splitext(path)
    if ext.lower() not in (".nrrd", ".nhdr"):
        root = path
    return root + ".json"


# ==========================================================================
# public API: reading
# ==========================================================================


def read_volume(path, *, max_voxels=DEFAULT_MAX_VOXELS):
    """Read a single 3-D NRRD volume.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.nrrd`` file with attached raw or gzip data.
    max_voxels : int, optional
        Refuse files whose header declares more voxels than this.

    Returns
    -------
    Volume
        ``us_from_ijk`` from ``space directions``/``space origin`` (converted
        to LPS if the file is RAS); timestamp and frame index from the custom
        fields if present (else 0).

    Raises
    ------
    RecordingError
        If the file is not a valid, supported, complete 3-D NRRD volume.
    OSError
        If the file cannot be opened.
    """
    path = os.fspath(path)
    max_voxels = _check_max_voxels(max_voxels)
    with open(path, "rb") as fh:
        info = _read_header(fh, path, max_voxels)
        if info.dimension != 3:
            raise _fail(path, f"expected a 3-D volume, got dimension {info.dimension}"
                        + (" (use read_sequence for 4-D files)" if info.dimension == 4 else ""))
        _check_kinds(info.header, path, spatial_axes=(0, 1, 2), list_axis=None)
        affine = _affine_from_header(info.header, path, spatial_axes=(0, 1, 2))
        timestamp = _float_field(info.header, _TIMESTAMP_KEY, path, default=0.0)
        frame_index = _int_field(info.header, _FRAME_INDEX_KEY, path, default=0)
        fov = _fov_field(info.header, path)
        data = _read_data(fh, info, path)
    return _make_volume(path, data, affine, timestamp, frame_index, fov)


def read_sequence(path, *, max_voxels=DEFAULT_MAX_VOXELS):
    """Read a 3D Slicer volume sequence (``.seq.nrrd``) and its JSON sidecar.

    Parameters
    ----------
    path : str or os.PathLike
        A 4-D NRRD with three spatial axes and one ``list`` axis (last, as
        Slicer >= 5 writes it, or first, as older Slicer wrote it).
    max_voxels : int, optional
        Refuse files whose header declares more voxels (all frames) than this.

    Returns
    -------
    Recording
        Timestamps from ``axis N index values`` (seconds; ``ms`` units are
        converted; 0..n-1 if absent), frame indices as stored or 0..n-1, and
        the sidecar's frames and metadata (None and ``{}`` if there is no
        sidecar).

    Raises
    ------
    RecordingError
        If the recording or its sidecar is corrupt, truncated, inconsistent
        or unsupported.
    OSError
        If the file cannot be opened.
    """
    path = os.fspath(path)
    max_voxels = _check_max_voxels(max_voxels)
    with open(path, "rb") as fh:
        info = _read_header(fh, path, max_voxels)
        if info.dimension != 4:
            raise _fail(path, f"expected a 4-D sequence (3 spatial axes and a list axis), got dimension "
                        f"{info.dimension}" + (" (use read_volume for 3-D files)" if info.dimension == 3 else ""))
        list_axis = _find_list_axis(info.header, path)
        spatial = (1, 2, 3) if list_axis == 0 else (0, 1, 2)
        _check_kinds(info.header, path, spatial_axes=spatial, list_axis=list_axis)
        affine = _affine_from_header(info.header, path, spatial_axes=spatial)
        n_frames = info.sizes[list_axis]
        times = _index_values(info.header, list_axis, n_frames, path)
        frame_indices = _frame_indices(info.header, n_frames, path)
        recording_id = info.header.get(_RECORDING_ID_KEY)
        fov = _fov_field(info.header, path)
        data = _read_data(fh, info, path)
    if list_axis == 0:  # C-order (nz, ny, nx, n) -> (n, nz, ny, nx)
        data = np.ascontiguousarray(np.moveaxis(data, -1, 0))
    volumes = tuple(_make_volume(path, data[t], affine, times[t], frame_indices[t], fov) for t in range(n_frames))
    frames, metadata = _read_sidecar(path, n_frames, recording_id)
    return Recording(volumes=volumes, timestamps_s=np.array(times), us_from_ijk=volumes[0].us_from_ijk,
                     frames=frames, metadata=metadata)


# ==========================================================================
# writing helpers
# ==========================================================================


def _check_write_path(path):
    path = os.fspath(path)
    if not isinstance(path, str):
        path = os.fsdecode(path)
    if not path.lower().endswith(".nrrd"):
        raise ValueError(f"path must end with '.nrrd', got {path!r}")
    return path


def _check_compression(compression):
    if compression not in _COMPRESSIONS:
        raise ValueError(f"compression must be one of {_COMPRESSIONS}, got {compression!r}")


def _check_volumes(volumes):
    if isinstance(volumes, Volume):
        raise TypeError("volumes must be a sequence of Volume, got a single Volume")
    try:
        vols = tuple(volumes)
    except TypeError as exc:
        raise TypeError(f"volumes must be a sequence of Volume, got {type(volumes).__name__}") from exc
    if not vols:
        raise ValueError("volumes must contain at least one Volume")
    first = vols[0]
    for i, vol in enumerate(vols):
        if not isinstance(vol, Volume):
            raise TypeError(f"volumes[{i}] must be a Volume, got {type(vol).__name__}")
        if vol.voxels.shape != first.voxels.shape:
            raise ValueError(f"volumes[{i}] has shape {vol.voxels.shape}, volumes[0] has {first.voxels.shape}")
        if vol.voxels.dtype != first.voxels.dtype:
            raise ValueError(f"volumes[{i}] has dtype {vol.voxels.dtype}, volumes[0] has {first.voxels.dtype}")
        if not np.array_equal(vol.us_from_ijk, first.us_from_ijk):
            raise ValueError(f"volumes[{i}] has a different us_from_ijk than volumes[0] "
                             "(a sequence file stores one geometry for all frames)")
    return vols


def _check_frames(frames, n_volumes):
    if frames is None:
        return None
    if isinstance(frames, (dict, str, bytes)):
        raise TypeError(f"frames must be a sequence of dicts, got {type(frames).__name__}")
    frames = list(frames)
    if len(frames) != n_volumes:
        raise ValueError(f"frames must have one entry per volume: got {len(frames)} frames for {n_volumes} volumes")
    out = []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise TypeError(f"frames[{i}] must be a dict, got {type(frame).__name__}")
        out.append(_to_jsonable(frame, f"frames[{i}]"))
    return out


def _check_metadata(metadata):
    if metadata is None:
        return {}
    if not isinstance(metadata, dict):
        raise TypeError(f"metadata must be a dict, got {type(metadata).__name__}")
    return _to_jsonable(metadata, "metadata")


def _to_jsonable(obj, where):
    """Recursively convert numpy values (and tuples) to plain JSON types."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, np.generic):
        return _to_jsonable(obj.item(), where)
    if isinstance(obj, numbers.Integral):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return _to_jsonable(obj.tolist(), where)
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            if not isinstance(key, str):
                raise TypeError(f"{where}: dict keys must be str, got {type(key).__name__} ({key!r})")
            out[str(key)] = _to_jsonable(value, f"{where}[{key!r}]")
        return out
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise TypeError(f"{where}: {type(obj).__name__} is not JSON-serialisable")


def _dumps_json(obj, indent=2):
    return json.dumps(obj, indent=indent) + "\n"


def _geometry_header(us_from_ijk, compression, *, list_axis):
    """pynrrd header fields for the geometry (NRRD axis order: i, j, k[, list])."""
    directions = np.array(us_from_ijk[:3, :3].T, dtype=np.float64)  # row a = us direction of index axis a
    kinds = ["domain", "domain", "domain"]
    if list_axis:
        directions = np.vstack([directions, np.full(3, np.nan)])  # written as 'none'
        kinds.append("list")
    return {
        "space": _LPS,
        "space directions": directions,
        "kinds": kinds,
        "encoding": compression,
        "space origin": np.array(us_from_ijk[:3, 3], dtype=np.float64),
    }


def _write_nrrd(fh, data, header):
    nrrd.write(fh, data, header, index_order="C", compression_level=_GZIP_LEVEL)


def _write_text_atomic(path, text):
    with _atomic_output(path) as fh:
        fh.write(text.encode("utf-8"))


@contextlib.contextmanager
def _atomic_output(path):
    """Yield a binary file handle whose content replaces ``path`` on success."""
    directory = os.path.dirname(os.path.abspath(path))
    tmp_path, fd = _create_temp_file(directory, os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_path)
        raise
    _fsync_directory(directory)


def _create_temp_file(directory, basename):
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp_path = os.path.join(directory, f".{basename}.{secrets.token_hex(6)}.tmp")
        try:
            return tmp_path, os.open(tmp_path, flags, 0o666)
        except FileExistsError:
            continue
    raise FileExistsError(f"could not create a temporary file for {basename!r} in {directory!r}")


def _fsync_directory(directory):
    """Best effort: make the rename durable (POSIX only)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ==========================================================================
# reading helpers
# ==========================================================================


@dataclasses.dataclass(frozen=True)
class _HeaderInfo:
    header: dict
    dimension: int
    sizes: tuple
    dtype: np.dtype
    encoding: str
    data_offset: int
    n_bytes: int


class _HeaderLines:
    """Line iterator over a binary file that stops at a byte limit.

    pynrrd's ``read_header`` consumes lines until the blank line that ends
    the header; counting the bytes handed out gives the data offset.
    """

    def __init__(self, fh, path, limit):
        self._fh = fh
        self._path = path
        self._limit = limit
        self._first = True
        self.n_bytes = 0
        self.terminated = False

    def __iter__(self):
        return self

    def __next__(self):
        if self.terminated:
            raise StopIteration
        line = self._fh.readline(self._limit - self.n_bytes + 1)
        if not line:
            raise StopIteration
        self.n_bytes += len(line)
        if self.n_bytes > self._limit:
            raise _fail(self._path, f"NRRD header is larger than {self._limit} bytes")
        if not self._first and line.decode("ascii", "ignore").rstrip() == "":
            self.terminated = True
        self._first = False
        return line


def _check_max_voxels(max_voxels):
    if isinstance(max_voxels, bool) or not isinstance(max_voxels, numbers.Integral) or max_voxels <= 0:
        raise ValueError(f"max_voxels must be a positive int, got {max_voxels!r}")
    return int(max_voxels)


def _read_header(fh, path, max_voxels):
    """Parse and validate the header; position ``fh`` at the data."""
    magic = fh.read(8)
    if not (magic.startswith(b"NRRD000") and magic[7:8].isdigit()):
        raise _fail(path, "not an NRRD file (missing 'NRRD000x' magic line)")
    fh.seek(0)
    lines = _HeaderLines(fh, path, _MAX_HEADER_BYTES)
    try:
        with np.errstate(invalid="ignore", over="ignore"):  # pynrrd casts e.g. 'sizes: 1e30' to int
            header = nrrd.read_header(lines)
    except RecordingError:
        raise
    except (nrrd.NRRDError, ValueError, TypeError, KeyError, IndexError, StopIteration, OverflowError) as exc:
        raise _fail(path, f"invalid NRRD header: {exc}") from exc
    if not lines.terminated:
        raise _fail(path, "NRRD header is not terminated by a blank line (truncated file?)")
    for field in ("type", "dimension", "sizes", "encoding"):
        if field not in header:
            raise _fail(path, f"NRRD header is missing the required field '{field}'")
    for field in ("data file", "datafile"):
        if field in header:
            raise _fail(path, "detached data files ('data file') are not supported; use an attached .nrrd")
    for field in ("line skip", "lineskip", "byte skip", "byteskip"):
        if header.get(field, 0) != 0:
            raise _fail(path, f"'{field}' is not supported")
    sizes = _check_sizes(header, path, max_voxels)
    dtype = _data_dtype(header, path)
    encoding = str(header["encoding"]).strip().lower()
    if encoding == "gz":
        encoding = "gzip"
    if encoding not in _COMPRESSIONS:
        raise _fail(path, f"unsupported NRRD encoding {header['encoding']!r} (supported: raw, gzip)")
    n_bytes = math.prod(sizes) * dtype.itemsize
    return _HeaderInfo(header=header, dimension=len(sizes), sizes=sizes, dtype=dtype, encoding=encoding,
                       data_offset=lines.n_bytes, n_bytes=n_bytes)


def _check_sizes(header, path, max_voxels):
    dimension = header["dimension"]
    try:
        sizes = tuple(int(s) for s in np.asarray(header["sizes"]).ravel())
    except (TypeError, ValueError, OverflowError) as exc:
        raise _fail(path, f"invalid 'sizes' field: {exc}") from exc
    if len(sizes) != dimension:
        raise _fail(path, f"'sizes' has {len(sizes)} entries but 'dimension' is {dimension}")
    if any(s <= 0 for s in sizes):
        raise _fail(path, f"'sizes' must be positive, got {list(sizes)}")
    total = math.prod(sizes)
    if total > max_voxels:
        raise _fail(path, f"header declares {total} voxels ({' x '.join(map(str, sizes))}), "
                    f"more than max_voxels={max_voxels}")
    return sizes


def _data_dtype(header, path):
    type_name = str(header["type"]).strip().lower()
    code = _NRRD_TYPES.get(type_name)
    if code is None:
        raise _fail(path, f"unsupported voxel type {header['type']!r} "
                    "(a Volume accepts uint8, uint16, int16 and float32)")
    dtype = np.dtype(code)
    if dtype.itemsize == 1:
        return dtype
    endian = str(header.get("endian", "")).strip().lower()
    if endian == "little":
        return dtype.newbyteorder("<")
    if endian == "big":
        return dtype.newbyteorder(">")
    raise _fail(path, f"'endian' must be 'little' or 'big' for type {header['type']!r}, got {header.get('endian')!r}")


def _read_data(fh, info, path):
    """Read and decode the payload into a C-order array of shape ``sizes[::-1]``."""
    buf = _read_raw(fh, info, path) if info.encoding == "raw" else _read_gzip(fh, info, path)
    data = buf.view(info.dtype).reshape(info.sizes[::-1])
    if not data.dtype.isnative:
        data = data.astype(data.dtype.newbyteorder("="))
    return data


def _read_raw(fh, info, path):
    available = os.fstat(fh.fileno()).st_size - info.data_offset
    if available < info.n_bytes:
        raise _fail(path, f"file is truncated: {available} data bytes, the header requires {info.n_bytes}")
    if available > info.n_bytes:
        raise _fail(path, f"{available - info.n_bytes} unexpected bytes after the {info.n_bytes} data bytes")
    fh.seek(info.data_offset)
    buf = np.empty(info.n_bytes, dtype=np.uint8)
    view = memoryview(buf)
    pos = 0
    while pos < info.n_bytes:
        got = fh.readinto(view[pos:pos + _CHUNK_BYTES])
        if not got:
            break
        pos += got
    if pos != info.n_bytes:
        raise _fail(path, f"file is truncated: read {pos} of {info.n_bytes} data bytes")
    return buf


def _read_gzip(fh, info, path):
    """Inflate gzip member(s) into exactly ``n_bytes``; anything else is an error."""
    n = info.n_bytes
    fh.seek(info.data_offset)
    buf = np.empty(n, dtype=np.uint8)  # lazily committed: a lying header costs no memory
    view = memoryview(buf)
    pos = 0
    inflater = zlib.decompressobj(zlib.MAX_WBITS | 16)
    pending = b""
    try:
        while True:
            if not pending:
                pending = fh.read(_CHUNK_BYTES)
                if not pending:
                    break
            if inflater.eof:  # another gzip member follows
                if pos == n:
                    raise _fail(path, "unexpected bytes after the gzip data")
                inflater = zlib.decompressobj(zlib.MAX_WBITS | 16)
            out = inflater.decompress(pending, n - pos + 1)
            if len(out) > n - pos:
                raise _fail(path, f"gzip data decompresses to more than the {n} bytes the header requires")
            view[pos:pos + len(out)] = out
            pos += len(out)
            pending = inflater.unused_data if inflater.eof else inflater.unconsumed_tail
    except zlib.error as exc:
        raise _fail(path, f"corrupt gzip data: {exc}") from exc
    if not inflater.eof:
        raise _fail(path, "gzip data is truncated (no end-of-stream marker)")
    if pos != n:
        raise _fail(path, f"gzip data decompresses to {pos} bytes, the header requires {n}")
    return buf


def _find_list_axis(header, path):
    kinds = header.get("kinds")
    if kinds is None or len(kinds) != 4:
        raise _fail(path, "a sequence needs a 'kinds' field with 4 entries (3 domain axes and a list axis)")
    list_axes = [a for a, kind in enumerate(kinds) if str(kind).lower() == "list"]
    if len(list_axes) != 1 or list_axes[0] not in (0, 3):
        raise _fail(path, f"expected kinds 'domain domain domain list' (or 'list domain domain domain'), got {kinds}")
    return list_axes[0]


def _check_kinds(header, path, *, spatial_axes, list_axis):
    kinds = header.get("kinds")
    if kinds is None:
        return
    if len(kinds) != header["dimension"]:
        raise _fail(path, f"'kinds' has {len(kinds)} entries but 'dimension' is {header['dimension']}")
    for axis in spatial_axes:
        if str(kinds[axis]).lower() not in _SPATIAL_KINDS:
            raise _fail(path, f"axis {axis} has kind {kinds[axis]!r}; expected a spatial 'domain' axis")


def _direction_rows(value, dimension, path):
    """'space directions' as a (dimension, 3) float array with NaN rows for 'none'."""
    if isinstance(value, np.ndarray):
        rows = np.array(value, dtype=np.float64)
    else:  # pynrrd's 'double vector list' mode: list of vectors or None
        try:
            rows = np.array([np.full(3, np.nan) if v is None else v for v in value], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise _fail(path, f"invalid 'space directions': {exc}") from exc
    if rows.shape != (dimension, 3):
        raise _fail(path, f"'space directions' must have {dimension} entries of 3 components (space dimension 3), "
                    f"got shape {rows.shape}")
    return rows


def _affine_from_header(header, path, *, spatial_axes):
    """Build ``us_from_ijk`` from the NRRD space fields."""
    space = header.get("space")
    if space is None:
        if header.get("space dimension") != 3:
            raise _fail(path, "header has neither 'space' nor 'space dimension: 3'")
        signs = np.ones(3)
    else:
        key = str(space).strip().lower()
        if key not in _SPACE_TO_LPS:
            raise _fail(path, f"unsupported space {space!r} (supported: {', '.join(_SPACE_TO_LPS)})")
        signs = np.array(_SPACE_TO_LPS[key])
    if "space directions" not in header:
        raise _fail(path, "header has no 'space directions' (voxel geometry unknown)")
    rows = _direction_rows(header["space directions"], header["dimension"], path)
    for axis in range(header["dimension"]):
        if axis in spatial_axes:
            if not np.all(np.isfinite(rows[axis])):
                raise _fail(path, f"'space directions' of spatial axis {axis} must be a finite vector")
        elif not np.all(np.isnan(rows[axis])):
            raise _fail(path, f"'space directions' of non-spatial axis {axis} must be 'none'")
    origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise _fail(path, f"'space origin' must be a finite 3-vector, got {origin.tolist()}")
    affine = np.eye(4)
    for column, axis in enumerate(spatial_axes):
        affine[:3, column] = rows[axis] * signs
    affine[:3, 3] = origin * signs
    return affine


def _float_field(header, key, path, *, default):
    if key not in header:
        return default
    try:
        value = float(header[key])
    except (TypeError, ValueError) as exc:
        raise _fail(path, f"custom field {key!r} is not a number: {header[key]!r}") from exc
    if not math.isfinite(value):
        raise _fail(path, f"custom field {key!r} must be finite, got {value}")
    return value


def _int_field(header, key, path, *, default):
    if key not in header:
        return default
    try:
        return int(str(header[key]).strip())
    except ValueError as exc:
        raise _fail(path, f"custom field {key!r} is not an integer: {header[key]!r}") from exc


def _index_values(header, list_axis, n_frames, path):
    """Per-frame times (s) from Slicer's ``axis N index values``."""
    keys = [f"axis {list_axis} index values", f"axis {3 - list_axis} index values"]
    raw = next((header[k] for k in keys if k in header), None)
    if raw is None:
        logger.warning("%s: no 'axis %d index values'; using frame numbers 0..%d as times",
                       path, list_axis, n_frames - 1)
        return [float(t) for t in range(n_frames)]
    tokens = str(raw).split()
    if len(tokens) != n_frames:
        raise _fail(path, f"'axis {list_axis} index values' has {len(tokens)} values for {n_frames} frames")
    try:
        values = [float(urllib.parse.unquote(tok)) for tok in tokens]
    except ValueError as exc:
        raise _fail(path, f"'axis {list_axis} index values' are not numeric times: {exc}") from exc
    if not all(math.isfinite(v) for v in values):
        raise _fail(path, f"'axis {list_axis} index values' must be finite")
    unit = _axis_unit(header, list_axis)
    if unit not in _TIME_UNIT_SCALE:
        raise _fail(path, f"unsupported time unit {unit!r} for the list axis (supported: s, ms)")
    scale = _TIME_UNIT_SCALE[unit]
    return values if scale == 1.0 else [v * scale for v in values]


def _axis_unit(header, axis):
    units = header.get("units")
    if not units or len(units) != header["dimension"]:
        return ""
    return str(units[axis]).strip().lower()


def _frame_indices(header, n_frames, path):
    raw = header.get(_FRAME_INDICES_KEY)
    if raw is None:
        return list(range(n_frames))
    try:
        values = [int(tok) for tok in str(raw).split()]
    except ValueError as exc:
        raise _fail(path, f"custom field {_FRAME_INDICES_KEY!r} is not a list of integers") from exc
    if len(values) != n_frames:
        raise _fail(path, f"custom field {_FRAME_INDICES_KEY!r} has {len(values)} values for {n_frames} frames")
    return values


def _fov_field(header, path):
    text = header.get(_FOV_KEY)
    if text is None:
        return None
    try:
        return FieldOfView.from_dict(json.loads(text))
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
        raise _fail(path, f"invalid {_FOV_KEY} field: {exc}") from exc


def _make_volume(path, data, affine, timestamp, frame_index, fov=None):
    try:
        return Volume(data, affine, timestamp_s=timestamp, frame_index=frame_index, field_of_view=fov)
    except (TypeError, ValueError) as exc:
        raise _fail(path, f"invalid volume: {exc}") from exc


def _read_sidecar(path, n_frames, recording_id):
    """Return ``(frames, metadata)`` from the sidecar, or ``(None, {})`` if absent."""
    json_path = sidecar_path(path)
    try:
        with open(json_path, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        return None, {}
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise _fail(json_path, f"invalid JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != SIDECAR_FORMAT:
        raise _fail(json_path, f"not an echoguide recording sidecar (expected \"format\": \"{SIDECAR_FORMAT}\")")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise _fail(json_path, f"invalid sidecar version {version!r}")
    if version > SIDECAR_VERSION:
        raise _fail(json_path, f"sidecar version {version} is newer than supported ({SIDECAR_VERSION})")
    stored_id = doc.get("recording_id")
    if recording_id is not None and stored_id is not None and stored_id != recording_id:
        raise _fail(json_path, f"sidecar belongs to another recording (recording_id {stored_id!r}, "
                    f"{os.path.basename(path)} has {recording_id!r})")
    declared = doc.get("n_frames")
    if not isinstance(declared, int) or isinstance(declared, bool):
        raise _fail(json_path, f"'n_frames' must be an integer, got {declared!r}")
    if declared != n_frames:
        raise _fail(json_path, f"'n_frames' is {declared} but {os.path.basename(path)} has {n_frames} frames")
    metadata = doc.get("metadata", {})
    if not isinstance(metadata, dict):
        raise _fail(json_path, "'metadata' must be an object")
    frames = doc.get("frames")
    if frames is not None:
        if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
            raise _fail(json_path, "'frames' must be a list of objects or null")
        if len(frames) != n_frames:
            raise _fail(json_path, f"'frames' has {len(frames)} entries but 'n_frames' is {n_frames}")
    return frames, metadata
