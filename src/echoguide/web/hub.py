"""The live hub: latest-value slots the pipeline publishes into and the web server reads from.

:class:`LiveHub` is the only thing a producer (the closed-loop pipeline, the
built-in simulation feed, a test) needs to know about the browser viewer. It
is thread-safe, has no asyncio in its interface, and keeps exactly one value
per slot (the newest volume, the newest state, the newest metrics, the current
settings), so a slow consumer can never make anything queue up::

    hub = LiveHub()
    with WebServer(hub, port=8000) as server:        # echoguide.web.server
        print("viewer at", server.url)
        for frame in source:
            hub.publish_volume(frame.volume, frame_index=frame.volume.frame_index)
            hub.publish_state({"frame_index": ..., "instrument": {...}, ...})
            hub.publish_metrics({"volume_rate_hz": 25.0, ...})
            mode = hub.settings.stereo_mode            # what the surgeon chose on the page

Binary volume message (``/ws/volumes``, one WebSocket binary message per volume)
--------------------------------------------------------------------------------
All integers little-endian::

    offset  size  field
    0       4     magic  b"EGVL"
    4       2     uint16 version (= 1)
    6       2     uint16 flags (0; reserved)
    8       4     uint32 header_length: offset of the first voxel byte
                  (12 + JSON bytes, the JSON padded with spaces to a multiple of 8)
    12      ...   UTF-8 JSON geometry (see below)
    header_length nz*ny*nx voxels, uint8, C order: index [k, j, i], i fastest

The JSON geometry object::

    {"shape": [nz, ny, nx], "dtype": "uint8",
     "us_from_ijk": [[4 floats] x 4],   # row-major 4x4, maps (i, j, k, 1) to mm, us frame
     "frame_index": int, "timestamp_s": float,    # the volume's acquisition time (source clock)
     "acquired_unix_s": float,                    # the same instant on the wall clock (time.time())
     "published_unix_s": float, "seq": int}       # when and in which order the hub received it

Only uint8 volumes are streamed (the native ultrasound type, what the viewer's
3D texture holds); :meth:`LiveHub.publish_volume` raises TypeError otherwise.

State schema (:meth:`LiveHub.publish_state`, sent as JSON on ``/ws/state``)
---------------------------------------------------------------------------
A JSON-able dict; every key is optional, missing or None means "unknown / not
drawn". Positions in mm and unit directions, all in the us frame::

    {
      "frame_index": int,              # volume these results were computed from
      "t_s": float,                    # that volume's acquisition time (source clock)
      "acquired_unix_s": float,        # the same instant, wall clock
      "source": str,                   # e.g. "simulation", "pipeline", "openigtlink"
      "instrument": {"tip_mm": [x, y, z], "direction": [dx, dy, dz],   # direction: tip -> handle
                     "status": str,     # "tracking" | "searching" | "lost" | "truth" | ...
                     "score": float},
      "target": {"position_mm": [x, y, z], "normal": [..], "direction1": [..], "direction2": [..],
                 "status": str},
      "robot": {"port_mm": [x, y, z],  # robot port (entry through the heart wall)
                "tip_mm": [x, y, z],   # where the robot believes the tip is
                "error_mm": float,     # tip-to-target tracking error
                "status": str},
      "truth": {"instrument_tip_mm": [..], "instrument_direction": [..],
                "target_position_mm": [..]},        # simulator ground truth, if any
      "latency_s": {str: float},       # stage latencies, e.g. {"acquired_to_tracked": 0.012}
      "timestamps_unix_s": {str: float}  # e.g. {"acquired": .., "received": .., "tracked": ..}
    }

numpy arrays and scalars are accepted and converted; the vector keys above are
checked (3 finite numbers or None) and everything must be JSON-serialisable
without NaN/inf, else ValueError names the offending key. The hub adds
``"seq"`` (publication order) and ``"published_unix_s"``.

Metrics (:meth:`LiveHub.publish_metrics`) are a free-form JSON-able dict of
str keys, served as ``"metrics"`` by ``GET /api/status`` and shown by the page
(numbers as they are; suggested keys: ``volume_rate_hz``,
``latency_ms`` ``{"p50": .., "p95": .., "p99": ..}``, ``tracking``,
``robot_error_mm``). The hub adds its own ``hub`` section (measured volume
rate, counts).

Settings
--------
:class:`ViewerSettings` (frozen) is what the page changes live: stereo mode,
eye separation, viewing distance, transfer function, depth range, overlays. Read the
current snapshot with :attr:`LiveHub.settings`; change it with
:meth:`LiveHub.update_settings` (partial dict, validated; the server calls it
for the page's ``POST /api/settings``).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import numbers
import struct
import threading
import time
from collections.abc import Callable, Mapping

import numpy as np

from echoguide.render.raycast import ultrasound_transfer
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = [
    "DEPTH_MAX_MM",
    "MAGIC",
    "STATE_VECTOR_KEYS",
    "STEREO_MODES",
    "VERSION",
    "LiveHub",
    "ViewerSettings",
    "VolumeMessage",
    "decode_volume",
    "encode_volume",
]

MAGIC = b"EGVL"
VERSION = 1
_FIXED = struct.Struct("<4sHHI")  # magic, version, flags, header_length
_MAX_STATE_BYTES = 256 * 1024

#: Stereo modes the viewer offers (WebXR is entered from the page where the browser supports it).
STEREO_MODES = ("mono", "anaglyph", "side-by-side")

#: The vector-valued state keys (section, key) that are validated as 3 finite numbers or None.
STATE_VECTOR_KEYS = (("instrument", "tip_mm"), ("instrument", "direction"), ("target", "position_mm"),
                     ("target", "normal"), ("target", "direction1"), ("target", "direction2"),
                     ("robot", "port_mm"), ("robot", "tip_mm"), ("truth", "instrument_tip_mm"),
                     ("truth", "instrument_direction"), ("truth", "target_position_mm"))

_OVERLAYS = ("instrument", "target", "port", "slices", "readout")

#: The deepest depth-range limit the viewer accepts (mm), and its default far limit: deeper than any echo volume,
#: so the default range clips nothing.
DEPTH_MAX_MM = 500.0


# --------------------------------------------------------------------------- settings


def _real(value, name, lo, hi):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")
    return v


def _depth_range(value):
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"depth_range_mm must be a [near, far] pair of depths in mm, got {value!r}")
    near = _real(value[0], "depth_range_mm[0] (near, mm)", 0.0, DEPTH_MAX_MM)
    far = _real(value[1], "depth_range_mm[1] (far, mm)", 0.0, DEPTH_MAX_MM)
    if not near < far:
        raise ValueError(f"depth_range_mm needs near < far, got near {near} mm, far {far} mm")
    return (near, far)


def _pair(value, name):
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"{name} must be a [low, high] pair, got {value!r}")
    return (_real(value[0], f"{name}[0]", 0.0, 1.0), _real(value[1], f"{name}[1]", 0.0, 1.0))


@dataclasses.dataclass(frozen=True)
class ViewerSettings:
    """Live viewer settings (what the settings panel of the page edits).

    Attributes
    ----------
    stereo_mode : {"mono", "anaglyph", "side-by-side"}
    eye_separation_mm : float
        Interocular distance, (0, 120] mm (thesis: the look-at point at 0.5 m, 63 mm).
    viewing_distance_m : float
        Distance at which the volume centre appears, [0.1, 5] m.
    tissue, bright : (float, float)
        Ramps of :func:`echoguide.render.ultrasound_transfer` (normalised value ``u``).
    tissue_opacity, bright_opacity : float
        Per-sample opacities at the top of the two ramps.
    depth_range_mm : (float, float)
        ``(near, far)``: the ray caster renders only the beam depths ``near <= z <= far`` (us frame, mm from
        the transducer face), e.g. to cut away the chest wall under the probe; ``0 <= near < far <=``
        :data:`DEPTH_MAX_MM`. The default, ``(0, DEPTH_MAX_MM)``, clips nothing. The CPU reference is
        :func:`echoguide.render.render` with the same ``depth_range_mm``.
    overlays : dict of str to bool
        ``instrument``, ``target``, ``port``, ``slices``, ``readout``.
    """

    stereo_mode: str = "anaglyph"
    eye_separation_mm: float = 63.0
    viewing_distance_m: float = 0.5
    tissue: tuple = (0.50, 0.72)
    tissue_opacity: float = 0.02
    bright: tuple = (0.72, 0.88)
    bright_opacity: float = 0.6
    depth_range_mm: tuple = (0.0, DEPTH_MAX_MM)
    overlays: Mapping = dataclasses.field(default_factory=lambda: {k: True for k in _OVERLAYS})

    def __post_init__(self):
        if self.stereo_mode not in STEREO_MODES:
            raise ValueError(f"stereo_mode must be one of {STEREO_MODES}, got {self.stereo_mode!r}")
        sep = _real(self.eye_separation_mm, "eye_separation_mm", 0.0, 120.0)
        if sep <= 0.0:
            raise ValueError("eye_separation_mm must be positive")
        object.__setattr__(self, "eye_separation_mm", sep)
        object.__setattr__(self, "viewing_distance_m", _real(self.viewing_distance_m, "viewing_distance_m", 0.1, 5.0))
        object.__setattr__(self, "tissue", _pair(self.tissue, "tissue"))
        object.__setattr__(self, "bright", _pair(self.bright, "bright"))
        object.__setattr__(self, "tissue_opacity", _real(self.tissue_opacity, "tissue_opacity", 0.0, 1.0))
        object.__setattr__(self, "bright_opacity", _real(self.bright_opacity, "bright_opacity", 0.0, 1.0))
        object.__setattr__(self, "depth_range_mm", _depth_range(self.depth_range_mm))
        ov = self.overlays
        if not isinstance(ov, Mapping):
            raise TypeError(f"overlays must be a mapping of {_OVERLAYS} to bool, got {type(ov).__name__}")
        unknown = sorted(set(ov) - set(_OVERLAYS))
        if unknown:
            raise ValueError(f"unknown overlays {unknown}; choose from {list(_OVERLAYS)}")
        for k, v in ov.items():
            if not isinstance(v, bool):
                raise TypeError(f"overlays[{k!r}] must be true or false, got {v!r}")
        full = {k: True for k in _OVERLAYS}
        full.update(ov)
        object.__setattr__(self, "overlays", full)
        self.transfer_lut()  # validates the ramps (raises ValueError naming them)

    def transfer_lut(self) -> np.ndarray:
        """The 256-entry opacity LUT, exactly :func:`echoguide.render.ultrasound_transfer` of these ramps."""
        return ultrasound_transfer(tissue=self.tissue, tissue_opacity=self.tissue_opacity, bright=self.bright,
                                   bright_opacity=self.bright_opacity)

    def to_dict(self) -> dict:
        """JSON-able dict, including ``transfer_lut`` (256 floats) for the viewer."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["tissue"], d["bright"] = list(self.tissue), list(self.bright)
        d["depth_range_mm"] = list(self.depth_range_mm)
        d["overlays"] = dict(self.overlays)
        d["transfer_lut"] = [float(x) for x in self.transfer_lut()]
        return d

    def updated(self, changes: Mapping) -> ViewerSettings:
        """A copy with ``changes`` applied (partial; ``overlays`` merges key by key).

        Raises
        ------
        TypeError, ValueError
            On an unknown key or an invalid value (the message names it).
        """
        if not isinstance(changes, Mapping):
            raise TypeError(f"settings changes must be a JSON object, got {type(changes).__name__}")
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names - {"transfer_lut"})
        if unknown:
            raise ValueError(f"unknown settings {unknown}; known: {sorted(names)}")
        kw = {k: v for k, v in changes.items() if k != "transfer_lut"}
        if "overlays" in kw:
            if not isinstance(kw["overlays"], Mapping):
                raise TypeError("overlays must be an object of name -> bool")
            merged = dict(self.overlays)
            merged.update(kw["overlays"])
            kw["overlays"] = merged
        return dataclasses.replace(self, **kw)


# --------------------------------------------------------------------------- volume messages


@dataclasses.dataclass(frozen=True, eq=False)
class VolumeMessage:
    """A decoded binary volume message: the geometry dict and the voxels (nz, ny, nx) uint8."""

    header: dict
    voxels: np.ndarray

    @property
    def frame_index(self) -> int:
        return int(self.header["frame_index"])

    def to_volume(self) -> Volume:
        return Volume(self.voxels, np.asarray(self.header["us_from_ijk"], dtype=np.float64),
                      timestamp_s=float(self.header["timestamp_s"]), frame_index=self.frame_index)


def encode_volume(volume: Volume, *, frame_index: int | None = None, acquired_unix_s: float | None = None,
                  seq: int = 0, published_unix_s: float | None = None) -> bytes:
    """Encode a uint8 :class:`~echoguide.Volume` as one binary volume message (format in the module docstring)."""
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be an echoguide.Volume, got {type(volume).__name__}")
    if volume.voxels.dtype != np.uint8:
        raise TypeError(f"the viewer streams uint8 volumes only, got dtype {volume.voxels.dtype} "
                        "(convert with a window, e.g. np.clip(v / scale * 255, 0, 255).astype(np.uint8))")
    if frame_index is None:
        frame_index = volume.frame_index
    if isinstance(frame_index, bool) or not isinstance(frame_index, numbers.Integral) or frame_index < 0:
        raise ValueError(f"frame_index must be a non-negative int, got {frame_index!r}")
    now = time.time()
    geometry = {
        "shape": list(volume.voxels.shape), "dtype": "uint8",
        "us_from_ijk": np.asarray(volume.us_from_ijk, dtype=np.float64).tolist(),
        "frame_index": int(frame_index), "timestamp_s": float(volume.timestamp_s),
        "acquired_unix_s": float(now if acquired_unix_s is None else acquired_unix_s),
        "published_unix_s": float(now if published_unix_s is None else published_unix_s), "seq": int(seq),
    }
    text = json.dumps(geometry, separators=(",", ":"), allow_nan=False).encode("utf-8")
    pad = (-(_FIXED.size + len(text))) % 8
    text += b" " * pad
    fixed = _FIXED.pack(MAGIC, VERSION, 0, _FIXED.size + len(text))
    return b"".join((fixed, text, volume.voxels.tobytes(order="C")))


def decode_volume(data: bytes) -> VolumeMessage:
    """Decode a binary volume message; ValueError on a malformed one (wrong magic, version, lengths)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < _FIXED.size:
        raise ValueError(f"volume message too short ({len(data)} bytes)")
    magic, version, _flags, header_length = _FIXED.unpack_from(data)
    if magic != MAGIC:
        raise ValueError(f"not a volume message (magic {magic!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise ValueError(f"unsupported volume message version {version} (this reader: {VERSION})")
    if not _FIXED.size <= header_length <= len(data):
        raise ValueError(f"header_length {header_length} out of range for a {len(data)}-byte message")
    header = json.loads(data[_FIXED.size:header_length].decode("utf-8"))
    shape = tuple(int(n) for n in header["shape"])
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"bad shape {shape}")
    n = shape[0] * shape[1] * shape[2]
    if len(data) - header_length != n:
        raise ValueError(f"voxel payload has {len(data) - header_length} bytes, shape {shape} needs {n}")
    voxels = np.frombuffer(data, dtype=np.uint8, count=n, offset=header_length).reshape(shape)
    return VolumeMessage(header, voxels)


# --------------------------------------------------------------------------- state validation


def _jsonable(value, path):
    """Convert numpy types to plain Python and check finiteness; ValueError names ``path``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), path)
    if isinstance(value, np.generic):
        return _jsonable(value.item(), path)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"state[{path}] must be finite (use None for unknown), got {v}")
        return v
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"state keys must be str, got {k!r} in {path or 'state'}")
            out[k] = _jsonable(v, f"{path}.{k}" if path else k)
        return out
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{path}[{n}]") for n, v in enumerate(value)]
    raise TypeError(f"state[{path}] is not JSON-able ({type(value).__name__})")


def _check_state(state):
    if not isinstance(state, Mapping):
        raise TypeError(f"state must be a dict, got {type(state).__name__}")
    out = _jsonable(state, "")
    for section, key in STATE_VECTOR_KEYS:
        sec = out.get(section)
        if sec is None:
            continue
        if not isinstance(sec, dict):
            raise TypeError(f"state[{section}] must be an object or None, got {type(sec).__name__}")
        v = sec.get(key)
        if v is not None and not (isinstance(v, list) and len(v) == 3
                                  and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise ValueError(f"state[{section}.{key}] must be 3 finite numbers (x, y, z) or None, got {v!r}")
    return out


# --------------------------------------------------------------------------- hub


@dataclasses.dataclass(frozen=True)
class _Slot:
    seq: int
    value: object


class LiveHub:
    """Thread-safe latest-value slots between a producer and the web server.

    Every ``publish_*`` replaces the previous value (nothing queues); each
    publication increments a per-slot sequence number. Listeners registered
    with :meth:`add_listener` (the server does this) are called with the slot
    name after each change, in the publishing thread; they must be quick and
    must not raise (exceptions are logged and swallowed).
    """

    SLOTS = ("volume", "state", "metrics", "settings")

    def __init__(self, settings: ViewerSettings | None = None) -> None:
        if settings is not None and not isinstance(settings, ViewerSettings):
            raise TypeError(f"settings must be a ViewerSettings, got {type(settings).__name__}")
        self._lock = threading.Lock()
        self._publish_lock = threading.Lock()
        self._slots = {name: _Slot(0, None) for name in self.SLOTS}
        self._slots["settings"] = _Slot(1, settings if settings is not None else ViewerSettings())
        self._listeners: list[Callable[[str], None]] = []
        self._volume_times = collections.deque(maxlen=50)  # wall-clock publication times, for the rate
        self._volume_bytes = 0

    # ---- producer side --------------------------------------------------------------
    def publish_volume(self, volume: Volume, *, frame_index: int | None = None,
                       acquired_unix_s: float | None = None) -> int:
        """Make ``volume`` the newest one (the previous is dropped). Returns its sequence number.

        Parameters
        ----------
        volume : Volume
            uint8 voxels (nz, ny, nx); its ``us_from_ijk`` and ``timestamp_s`` are sent along.
        frame_index : int, optional
            Frame number shown and matched against states (default ``volume.frame_index``).
        acquired_unix_s : float, optional
            Wall-clock (``time.time()``) acquisition instant, for end-to-end latency;
            default: now.

        Encoding (one copy of the voxels, ~1 ms for 1.25 MB) happens here, in the caller's thread.
        """
        if acquired_unix_s is not None:
            if isinstance(acquired_unix_s, bool) or not isinstance(acquired_unix_s, numbers.Real) \
                    or not math.isfinite(acquired_unix_s):
                raise ValueError(f"acquired_unix_s must be a finite number of seconds, got {acquired_unix_s!r}")
            acquired_unix_s = float(acquired_unix_s)
        with self._publish_lock:  # serialises publishers so the sequence number in the message is the slot's
            now = time.time()
            seq = self._slots["volume"].seq + 1
            data = encode_volume(volume, frame_index=frame_index, acquired_unix_s=acquired_unix_s, seq=seq,
                                 published_unix_s=now)
            with self._lock:
                self._slots["volume"] = _Slot(seq, data)
                self._volume_times.append(now)
                self._volume_bytes = len(data)
        self._notify("volume")
        return seq

    def publish_state(self, state: Mapping) -> int:
        """Make ``state`` (schema in the module docstring) the newest state. Returns its sequence number."""
        clean = _check_state(state)
        text = json.dumps(clean, allow_nan=False)
        if len(text) > _MAX_STATE_BYTES:
            raise ValueError(f"state is {len(text)} bytes as JSON; the limit is {_MAX_STATE_BYTES}")
        with self._lock:
            seq = self._slots["state"].seq + 1
            clean["seq"] = seq
            clean["published_unix_s"] = time.time()
            self._slots["state"] = _Slot(seq, clean)
        self._notify("state")
        return seq

    def publish_metrics(self, metrics: Mapping) -> int:
        """Replace the metrics dict (JSON-able, str keys) served by ``/api/status``. Returns its sequence number."""
        if not isinstance(metrics, Mapping):
            raise TypeError(f"metrics must be a dict, got {type(metrics).__name__}")
        clean = _jsonable(metrics, "")
        with self._lock:
            seq = self._slots["metrics"].seq + 1
            self._slots["metrics"] = _Slot(seq, clean)
        self._notify("metrics")
        return seq

    # ---- settings ---------------------------------------------------------------------
    @property
    def settings(self) -> ViewerSettings:
        """The current viewer settings (an immutable snapshot)."""
        with self._lock:
            return self._slots["settings"].value

    def update_settings(self, changes: Mapping) -> ViewerSettings:
        """Apply a partial settings change atomically; returns the new settings.

        Raises
        ------
        TypeError, ValueError
            On an unknown key or invalid value; the settings are then unchanged.
        """
        with self._lock:
            new = self._slots["settings"].value.updated(changes)
            self._slots["settings"] = _Slot(self._slots["settings"].seq + 1, new)
        self._notify("settings")
        return new

    # ---- consumer side ------------------------------------------------------------------
    def latest(self, slot: str) -> tuple[int, object]:
        """``(seq, value)`` of a slot (``"volume"``: encoded message bytes; seq 0: nothing yet)."""
        if slot not in self.SLOTS:
            raise ValueError(f"slot must be one of {self.SLOTS}, got {slot!r}")
        with self._lock:
            s = self._slots[slot]
            return s.seq, s.value

    def seq(self, slot: str) -> int:
        return self.latest(slot)[0]

    def hub_metrics(self) -> dict:
        """What the hub measures itself: volumes published, measured volume rate, message size."""
        with self._lock:
            times = list(self._volume_times)
            n = self._slots["volume"].seq
            size = self._volume_bytes
            last_state = self._slots["state"].seq
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and times[-1] > times[0] else None
        age = time.time() - times[-1] if times else None
        return {"volumes_published": n, "states_published": last_state, "volume_rate_hz": rate,
                "volume_message_bytes": size, "last_volume_age_s": age}

    def add_listener(self, callback: Callable[[str], None]) -> None:
        """Call ``callback(slot_name)`` after every change (from the publishing thread)."""
        if not callable(callback):
            raise TypeError("callback must be callable")
        with self._lock:
            self._listeners.append(callback)

    def remove_listener(self, callback: Callable[[str], None]) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)

    def _notify(self, slot: str) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for cb in listeners:
            try:
                cb(slot)
            except Exception:  # a broken listener must not break the producer
                logger.exception("LiveHub listener failed on %s", slot)
