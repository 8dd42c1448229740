"""CRC-64/ECMA-182 as OpenIGTLink uses it (poly 0x42F0E1EBA9EA3693, MSB-first, init 0, no final xor).

Computed by anycrc (a C implementation: about 0.05 ms for a 1.25 MB volume
on the development machine, against about 4 ms for crcmod, pyigtl's choice).
It accepts any bytes-like object (bytes, memoryview, numpy array) without a
copy, and chains: ``crc64(b, crc64(a)) == crc64(a + b)``.
"""

from __future__ import annotations

import anycrc

__all__ = ["crc64"]

_MODEL = anycrc.Model("CRC64-ECMA-182")


def crc64(data, crc: int = 0) -> int:
    """CRC-64/ECMA-182 of ``data``, continuing from ``crc`` (0 for a new checksum).

    Parameters
    ----------
    data : bytes-like
        Must not be modified by another thread during the call.
    crc : int
        The CRC of the preceding data, to checksum a message in parts.

    Returns
    -------
    int
    """
    return _MODEL.calc(data, crc) if crc else _MODEL.calc(data)
