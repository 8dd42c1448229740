"""Grey levels at the trackers' boundary: every accepted scalar type on one 0-255 display scale.

Ultrasound volumes are log-compressed displays, natively 8 bit; the
trackers' tests are ratios or are stated on the 0-255 scale of that display.
A volume of another scalar type is put on that scale once, at the boundary,
so that it gives the same poses as its 8-bit equivalent:

- values that are all ``q`` times an integer in 0..255 (``uint8 * 257`` or
  ``* 256`` in a uint16, ``uint8 / 255`` in a float32, ``uint8 * 128`` in an
  int16) *are* an 8-bit volume: it is recovered exactly (a uint8 array);
- other uint16 / int16 volumes are taken at their type's full scale
  (65535, 32767), other float32 volumes in [0, 1] at full scale 1 and in
  [0, 255] as grey levels (a float32 array on the 0-255 scale);
- negative values, and float32 volumes beyond 255, are refused with a
  ``ValueError``: no display scale can be told from them.
"""

from __future__ import annotations

import numpy as np

from echoguide.volume import Volume

__all__ = ["tracking_voxels"]

#: values examined to recognise a scaled 8-bit volume (a strided subsample)
_LATTICE_SAMPLE = 1 << 16


#: conventional factors from an 8-bit volume to each type (tried first, in order)
_FACTORS = {np.dtype(np.float32): (1.0 / 255.0, 1.0), np.dtype(np.uint16): (257.0, 256.0, 16.0, 1.0),
            np.dtype(np.int16): (128.0, 129.0, 1.0)}


def _is_lattice(values: np.ndarray, q: float) -> bool:
    k = values / q
    return bool(k.max() <= 255.0 + 1e-6 and np.max(np.abs(k - np.rint(k))) <= 1e-3)


def _lattice_step(values: np.ndarray, dtype) -> float | None:
    """``q`` if every value is ``q`` times an integer in 0..255, else None.

    The conventional factors of the type are tried first (``/ 255`` into [0, 1], ``* 257`` into
    16 bits, ...): a volume with few grey levels sharing a divisor is then not taken for a
    coarser one. Otherwise the smallest step between the values, divided down as far as 255 allows.
    """
    for q in _FACTORS.get(np.dtype(dtype), ()):
        if _is_lattice(values, q):
            return q
    u = np.unique(values)
    u = u[u > 0]
    if u.size == 0:
        return None
    d = np.diff(u)
    q = float(min(u[0], d.min())) if d.size else float(u[0])
    if not q > 0:
        return None
    q /= max(1.0, np.floor(255.0 / max(float(u[-1]) / q, 1.0)))  # the finest step that still fits 0..255
    return q if _is_lattice(u, q) else None


def tracking_voxels(volume: Volume) -> np.ndarray:
    """The voxels of ``volume`` on the trackers' 0-255 scale: uint8 as is, other types converted once.

    Raises
    ------
    ValueError
        For negative values, or a float32 volume with values above 255 (see the module docstring).
    """
    vox = volume.voxels
    if vox.dtype == np.uint8:
        return vox
    flat = vox.reshape(-1)
    lo = float(flat.min())
    if lo < 0:
        raise ValueError(f"volume.voxels: negative values ({lo:g}) have no display scale; "
                         "give the trackers a B-mode (envelope, log-compressed) volume")
    step = max(1, flat.size // _LATTICE_SAMPLE)
    q = _lattice_step(flat[::step], vox.dtype)
    if q is not None:
        k = np.rint(vox / q)
        if float(np.max(np.abs(k - vox / q))) <= 1e-3 and float(k.max()) <= 255:
            return k.astype(np.uint8)
    if vox.dtype == np.uint16:
        full = 65535.0
    elif vox.dtype == np.int16:
        full = 32767.0
    else:
        hi = float(flat.max())
        if hi <= 1.0:
            full = 1.0
        elif hi <= 255.0:
            full = 255.0
        else:
            raise ValueError(f"volume.voxels: float32 values up to {hi:g}: expected a display scale of [0, 1] "
                             "or [0, 255]; rescale the volume (or convert it to uint8)")
    return (vox.astype(np.float32) * np.float32(255.0 / full))
