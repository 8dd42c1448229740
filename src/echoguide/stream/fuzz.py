"""A seeded, dependency-free mutational fuzzer for the OpenIGTLink decoder (used by the benchmark).

Inputs are valid messages of every implemented type (header versions 1 and
2, with metadata, subvolumes, both data endians), mutated by bit flips,
extreme byte values, truncation, extension, splicing and overwrites of the
length/version/size fields, plus pure random bytes. Each input goes through
:func:`~echoguide.stream.codec.decode` and, in random chunk sizes, through a
:class:`~echoguide.stream.codec.MessageReader` with a small size cap. The
decoder passes when it never raises anything but
:class:`~echoguide.stream.codec.IgtlError`, never allocates a body above the
cap, and handles every input in bounded time (the slowest is reported).
The tests run a hypothesis-driven version of the same properties.
"""

from __future__ import annotations

import struct
import time

import numpy as np

from echoguide.stream import codec as c

__all__ = ["seed_corpus", "mutate", "check_input", "fuzz_decoder"]


def seed_corpus() -> list:
    """Valid encoded messages of every implemented type."""
    rng = np.random.default_rng(0)
    m = np.eye(4)
    m[:3, 3] = [1.5, -2.0, 3.25]
    msgs = []
    for v in (1, 2):
        meta = {"frame": "1", "ключ": "värde"} if v == 2 else {}
        kw = dict(header_version=v, metadata=meta, device_name="Dev", timestamp_s=12.5)
        msgs += [
            c.ImageMessage(voxels=rng.integers(0, 255, (3, 4, 5), dtype=np.uint8), ijk_to_world=m, **kw),
            c.ImageMessage(voxels=rng.integers(0, 999, (2, 3, 2), dtype=np.uint16).astype(">u2"),
                           ijk_to_world=m, coordinate_system="lps", size_xyz=(4, 4, 4),
                           subvolume_offset_xyz=(1, 1, 1), **kw),
            c.ImageMessage(voxels=rng.normal(size=(2, 2, 2, 3)).astype(np.float32), ijk_to_world=m, **kw),
            c.TransformMessage(matrix=m, **kw),
            c.PositionMessage(position_mm=(1, 2, 3), quaternion=(0.5, 0.5, 0.5, 0.5), **kw),
            c.StatusMessage(code=4, subcode=-3, error_name="Lost", status_message="x", **kw),
            c.StringMessage(text="héllo", **kw),
            c.QueryMessage(prefix="GET", data_type="TRANSFORM", **kw),
            c.QueryMessage(prefix="RTS", data_type="TDATA", body=b"\x01", **kw),
            c.UnknownMessage(wire_type="OTHER", body=b"abc", **kw),
            c.EmptyMessage(data_type="TRANSFORM", **kw),
        ]
    msgs.append(c.StatusMessage(code=1, status_message="ok", header_version=2))  # v2, empty metadata table
    return [c.encode(msg) for msg in msgs]


def _fix_crc(b: bytearray) -> None:
    if len(b) >= 58:
        b[50:58] = struct.pack(">Q", c.crc64(bytes(b[58:])))


def mutate(data: bytes, rng: np.random.Generator, corpus: list) -> bytes:
    """One random mutation (possibly stacked) of ``data``."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 11))
        if op == 0 and b:  # bit flips
            for _ in range(int(rng.integers(1, 8))):
                i = int(rng.integers(0, len(b)))
                b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and b:  # extreme bytes
            i = int(rng.integers(0, len(b)))
            b[i] = int(rng.choice([0x00, 0xFF, 0x7F, 0x80, 0x01]))
        elif op == 2:  # truncate
            b = b[:int(rng.integers(0, len(b) + 1))]
        elif op == 3:  # extend
            b += rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
        elif op == 4:  # splice with another seed
            other = corpus[int(rng.integers(0, len(corpus)))]
            cut = int(rng.integers(0, len(b) + 1))
            b = b[:cut] + other[int(rng.integers(0, len(other) + 1)):]
        elif op == 5 and len(b) >= 50:  # body size field
            size = int(rng.choice([0, 1, len(b) - 58, len(b) - 57, 2**20, 2**31, 2**64 - 1,
                                   int(rng.integers(0, 2**16))]))
            b[42:50] = struct.pack(">Q", max(0, min(size, 2**64 - 1)))
        elif op == 6 and len(b) >= 2:  # version
            b[0:2] = struct.pack(">H", int(rng.choice([0, 1, 2, 3, 0xFFFF])))
        elif op == 7 and len(b) >= 70:  # extended-header / first content u16/u32 fields
            off = 58 + 2 * int(rng.integers(0, 6))
            b[off:off + 2] = struct.pack(">H", int(rng.choice([0, 1, 11, 12, 13, 0xFFFF, int(rng.integers(0, 300))])))
        elif op == 8 and len(b) > 60:  # random word inside the body (image sizes, metadata sizes...)
            off = int(rng.integers(58, len(b) - 1))
            b[off:off + 2] = struct.pack(">H", int(rng.integers(0, 0x10000)))
        elif op == 9:  # random bytes
            b = bytearray(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes())
        else:  # swap the type name
            if len(b) >= 14:
                name = [b"IMAGE", b"TRANSFORM", b"POSITION", b"STATUS", b"STRING", b"GET_TRANS", b"STT_TDATA",
                        b"RTS_", b"X"][int(rng.integers(0, 9))]
                b[2:14] = name.ljust(12, b"\0")
        if rng.random() < 0.6:  # make most mutants pass the CRC so the content parsers are exercised
            _fix_crc(b)
    return bytes(b)


def check_input(data: bytes, rng: np.random.Generator, *, cap: int) -> tuple[int, float]:
    """Run one input through ``decode`` and a chunked ``MessageReader``.

    Returns ``(largest body allocated, seconds)``; raises AssertionError if the
    decoder raised something other than IgtlError or allocated above ``cap``.
    """
    t0 = time.perf_counter()
    try:
        c.decode(data, max_body_bytes=cap)
    except c.IgtlError:
        pass
    reader = c.MessageReader(max_body_bytes=cap, keep_unknown=bool(rng.random() < 0.5))
    mv = memoryview(data)
    pos = 0
    try:
        while pos < len(mv):
            n = int(rng.integers(1, 64)) if rng.random() < 0.5 else len(mv) - pos
            reader.feed(mv[pos:pos + n])
            pos += n
    except c.ProtocolError:
        pass
    alloc = reader.stats.largest_allocation_bytes
    if alloc > cap:
        raise AssertionError(f"allocated {alloc} bytes, cap {cap}")
    return alloc, time.perf_counter() - t0


def fuzz_decoder(n_inputs: int = 100_000, *, seed: int = 0, cap: int = 1 << 20) -> dict:
    """Fuzz the decoder; returns a summary dict (raises on the first failure, with the input in hex)."""
    rng = np.random.default_rng(seed)
    corpus = seed_corpus()
    t0 = time.perf_counter()
    worst_s = 0.0
    largest = 0
    decoded_ok = 0
    for i in range(n_inputs):
        base = corpus[int(rng.integers(0, len(corpus)))]
        data = base if i < len(corpus) else mutate(base, rng, corpus)
        try:
            alloc, dt = check_input(data, rng, cap=cap)
        except AssertionError:
            raise
        except Exception as exc:
            raise AssertionError(f"decoder raised {type(exc).__name__}: {exc} on input {data.hex()}") from exc
        try:
            c.decode(data, max_body_bytes=cap)
            decoded_ok += 1
        except c.IgtlError:
            pass
        worst_s = max(worst_s, dt)
        largest = max(largest, alloc)
    return {"inputs": n_inputs, "seed": seed, "cap_bytes": cap, "largest_allocation_bytes": largest,
            "decoded_as_valid": decoded_ok, "slowest_input_ms": round(1e3 * worst_s, 3),
            "seconds": round(time.perf_counter() - t0, 2), "failures": 0}
