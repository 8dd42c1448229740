"""Record a live stream (volumes, poses, timestamps) to a Slicer ``.seq.nrrd`` plus a JSON sidecar.

The file layout is exactly :func:`echoguide.io.write_sequence`'s (4-D NRRD,
list axis last, ``axis 3 index values`` = timestamps, sidecar with per-frame
data), so :func:`echoguide.io.read_sequence`, :class:`PlaybackSource`,
``echoguide render`` and 3D Slicer read it.

Memory stays flat however long the recording: voxels are appended to a spool
file next to the target as they arrive. :meth:`SequenceRecorder.close`
writes the final file to a temporary name (header, then the spooled data),
fsyncs it and renames it over the target, then writes the sidecar
atomically; until then the target is untouched, and on an error the
temporaries are removed. Volumes whose shape, dtype or geometry differ from
the first are skipped and counted (a sequence file has one geometry).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import secrets
import shutil
import time
import uuid

import numpy as np

from echoguide import io
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["SequenceRecorder", "pose_frame", "record_source"]

_NRRD_TYPE = {"u1": "uint8", "u2": "uint16", "i2": "int16", "f4": "float"}


def _fmt(x) -> str:
    return repr(float(x))


def _vec(v) -> str:
    return "(" + ",".join(_fmt(x) for x in v) + ")"


def _jsonable(obj, where):
    """Plain JSON types from numpy values (checked when a frame is added, not at the end)."""
    if obj is None or isinstance(obj, (bool, str, int, float)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise TypeError(f"{where}: dict keys must be str")
        return {k: _jsonable(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise TypeError(f"{where}: {type(obj).__name__} is not JSON-serialisable")


def pose_frame(instrument=None, target=None) -> dict:
    """Per-frame sidecar fields for tracked poses (the names ``echoguide render --overlays`` reads)."""
    out = {}
    if instrument is not None:
        out.update(instrument_status=str(instrument.status),
                   instrument_tip_mm=None if instrument.tip_mm is None else np.asarray(instrument.tip_mm).tolist(),
                   instrument_direction=None if instrument.direction is None
                   else np.asarray(instrument.direction).tolist(),
                   us_from_instr=None if instrument.us_from_instr is None
                   else np.asarray(instrument.us_from_instr).tolist())
    if target is not None:
        out.update(target_status=str(target.status),
                   target_position_mm=None if target.position_mm is None else np.asarray(target.position_mm).tolist(),
                   target_normal=None if target.normal is None else np.asarray(target.normal).tolist(),
                   us_from_target=None if target.us_from_target is None
                   else np.asarray(target.us_from_target).tolist())
    return out


class SequenceRecorder:
    """Append volumes (and per-frame JSON data) to a recording; finish atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Target ``FILE.seq.nrrd``.
    metadata : dict, optional
        Recording-level JSON-able metadata for the sidecar.
    max_frames : int, optional
        Further volumes are refused (``add`` returns False).

    Use as a context manager: on leaving the block the recording is finished
    (also after an exception or Ctrl-C, so what was recorded is kept), or
    discarded when empty.
    """

    def __init__(self, path, *, metadata: dict | None = None, max_frames: int | None = None):
        path = os.fspath(path)
        if not path.lower().endswith(".nrrd"):
            raise ValueError(f"path must end with '.nrrd' (FILE.seq.nrrd), got {path!r}")
        if metadata is not None and not isinstance(metadata, dict):
            raise TypeError(f"metadata must be a dict, got {type(metadata).__name__}")
        if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 1):
            raise ValueError(f"max_frames must be a positive int, got {max_frames!r}")
        self.path = path
        self.metadata = dict(metadata or {})
        self.max_frames = max_frames
        directory = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(directory):
            raise FileNotFoundError(f"output folder does not exist: {directory}")
        self._spool_path = os.path.join(directory, f".{os.path.basename(path)}.{secrets.token_hex(6)}.spool")
        self._spool = open(self._spool_path, "xb")
        self._first: Volume | None = None
        self._times: list[float] = []
        self._indices: list[int] = []
        self._frames: list[dict] = []
        self.skipped = 0
        self._done = False
        self._started_wall = time.time()

    def __len__(self) -> int:
        return len(self._times)

    def add(self, volume: Volume, frame: dict | None = None) -> bool:
        """Append a volume and its per-frame data; False if refused (geometry differs or ``max_frames``)."""
        if self._done:
            raise ValueError("the recording is already finished")
        if not isinstance(volume, Volume):
            raise TypeError(f"volume must be a Volume, got {type(volume).__name__}")
        if self.max_frames is not None and len(self) >= self.max_frames:
            return False
        first = self._first
        if first is None:
            if volume.voxels.dtype.str[1:] not in _NRRD_TYPE:
                raise ValueError(f"unsupported dtype {volume.voxels.dtype}")
            self._first = first = volume
        elif (volume.voxels.shape != first.voxels.shape or volume.voxels.dtype != first.voxels.dtype
              or not np.array_equal(volume.us_from_ijk, first.us_from_ijk)):
            self.skipped += 1
            if self.skipped == 1 or self.skipped % 100 == 0:
                logger.warning("%s: skipped %d volume(s) whose geometry differs from the first", self.path,
                               self.skipped)
            return False
        if self._times and volume.timestamp_s <= self._times[-1]:
            logger.debug("%s: non-increasing timestamp %.6f", self.path, volume.timestamp_s)
        self._spool.write(memoryview(np.ascontiguousarray(volume.voxels)).cast("B"))
        self._times.append(volume.timestamp_s)
        self._indices.append(volume.frame_index)
        self._frames.append(_jsonable(dict(frame), f"frames[{len(self._frames)}]") if frame else {})
        return True

    def close(self) -> str | None:
        """Finish: write the ``.seq.nrrd`` and sidecar atomically; return the path (None if no volume)."""
        if self._done:
            return self.path if self._times else None
        self._done = True
        try:
            self._spool.close()
            if not self._times:
                logger.warning("%s: no volume recorded; nothing written", self.path)
                return None
            self._write_final()
        finally:
            with contextlib.suppress(OSError):
                os.unlink(self._spool_path)
        return self.path

    def abort(self) -> None:
        """Discard everything recorded; the target is left untouched."""
        self._done = True
        self._spool.close()
        with contextlib.suppress(OSError):
            os.unlink(self._spool_path)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _header_text(self, recording_id: str) -> str:
        v = self._first
        nz, ny, nx = v.voxels.shape
        a = v.us_from_ijk
        dt = v.voxels.dtype
        lines = [
            "NRRD0004",
            "# Complete NRRD file format specification at:",
            "# http://teem.sourceforge.net/nrrd/format.html",
            f"type: {_NRRD_TYPE[dt.str[1:]]}",
            "dimension: 4",
            "space: left-posterior-superior",
            f"sizes: {nx} {ny} {nz} {len(self._times)}",
            f"space directions: {_vec(a[:3, 0])} {_vec(a[:3, 1])} {_vec(a[:3, 2])} none",
            "kinds: domain domain domain list",
            'labels: "" "" "" "time"',
            'units: "" "" "" "s"',
        ]
        if dt.itemsize > 1:
            lines.append(f"endian: {'little' if dt.byteorder == '<' or (dt.byteorder == '=' and np.little_endian) else 'big'}")
        lines += [
            "encoding: raw",
            f"space origin: {_vec(a[:3, 3])}",
            "DataNodeClassName:=vtkMRMLScalarVolumeNode",
            "axis 3 index type:=numeric",
            "axis 3 index values:=" + " ".join(_fmt(t) for t in self._times),
            "echoguide_frame_indices:=" + " ".join(str(i) for i in self._indices),
            f"echoguide_recording_id:={recording_id}",
        ]
        return "\n".join(lines) + "\n\n"

    def _write_final(self):
        recording_id = uuid.uuid4().hex
        directory = os.path.dirname(os.path.abspath(self.path))
        tmp = os.path.join(directory, f".{os.path.basename(self.path)}.{secrets.token_hex(6)}.tmp")
        try:
            with open(tmp, "xb") as out:
                out.write(self._header_text(recording_id).encode("ascii"))
                with open(self._spool_path, "rb") as spool:
                    shutil.copyfileobj(spool, out, 4 << 20)
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        times = self._times
        duration = times[-1] - times[0]
        meta = {"recorded_by": "echoguide.stream.recorder", "started_unix_s": self._started_wall,
                "n_skipped_geometry": self.skipped,
                "mean_rate_hz": (len(times) - 1) / duration if duration > 0 and math.isfinite(duration) else None,
                **self.metadata}
        io.write_json_atomic(io.sidecar_path(self.path), {
            "format": io.SIDECAR_FORMAT, "version": io.SIDECAR_VERSION, "recording_id": recording_id,
            "n_frames": len(times), "metadata": meta, "frames": self._frames})
        logger.info("recorded %d volumes to %s", len(times), self.path)


def record_source(source, path, *, n_frames: int | None = None, duration_s: float | None = None,
                  track: bool = False, metadata: dict | None = None, progress=None) -> dict:
    """Record volumes from a source (and optionally tracked poses) until done, time is up, or Ctrl-C.

    Parameters
    ----------
    source : VolumeSource
        An :class:`~echoguide.stream.sources.IgtlVolumeSource` also records the
        sender's newest TRANSFORMs and the wall-clock receive time per frame.
    path : str or os.PathLike
        Target ``FILE.seq.nrrd``.
    n_frames, duration_s : optional
        Stop after this many volumes / seconds (wall clock).
    track : bool
        Run the instrument and target trackers and store their poses.
    metadata : dict, optional
    progress : callable(n_recorded), optional

    Returns
    -------
    dict
        ``path``, ``frames``, ``skipped``, ``dropped`` (source-side), ``seconds``.
    """
    from echoguide.stream.sources import IgtlVolumeSource

    itrack = ttrack = None
    if track:
        from echoguide.track.radon import tracking_problem

        itrack, ttrack = _trackers()
    t0 = time.monotonic()
    interrupted = False
    rec = SequenceRecorder(path, metadata={"source": type(source).__name__, **(metadata or {})})
    try:
        items = source.received_volumes() if isinstance(source, IgtlVolumeSource) else iter(source)
        for item in items:
            vol = item.volume
            frame = {"t_s": vol.timestamp_s}
            if isinstance(source, IgtlVolumeSource):
                frame["received_unix_s"] = time.time()
                frame["device_name"] = item.message.device_name
                if item.transforms:
                    frame["transforms"] = {k: m.matrix.tolist() for k, m in item.transforms.items()}
            if track:
                problem = tracking_problem(vol)
                if problem is None:
                    ip = itrack.update(vol)
                    tp = ttrack.update(vol, exclude=ip)
                    frame.update(pose_frame(ip, tp))
                else:  # a 2-D slice or an unmappable grey scale: recorded, not tracked, and said so
                    frame["not_tracked"] = problem
            rec.add(vol, frame)
            if progress is not None:
                progress(len(rec))
            if n_frames is not None and len(rec) >= n_frames:
                break
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
    except KeyboardInterrupt:
        interrupted = True
        logger.info("interrupted; finishing the recording")
    finally:
        out = rec.close()
    return {"path": out, "frames": len(rec), "skipped": rec.skipped,
            "dropped": getattr(source, "dropped", 0), "seconds": round(time.monotonic() - t0, 3),
            "interrupted": interrupted}


def _trackers():
    from echoguide.markers import MarkerLayout
    from echoguide.track import InstrumentModel, InstrumentTracker, TargetTracker

    # the chapter 3 anchor driver (2.1 mm, the thesis' markers), described here, not taken from the simulator:
    # stream/ never imports sim/ (issue 19 item 3 replaces this with the shipped instrument file)
    return InstrumentTracker(InstrumentModel(diameter_mm=2.1, markers=MarkerLayout())), TargetTracker()
