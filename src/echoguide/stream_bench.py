"""``echoguide bench stream``: OpenIGTLink streaming over loopback, decoder fuzzing, pyigtl baseline.

Measured in one run:

- sustained: default-size volumes (the thesis probe, 128 x 48 x 204 uint8)
  sent at 25 Hz for 60 s by a separate sender *process* to an
  :class:`~echoguide.stream.sources.IgtlVolumeSource` (listen mode) and
  consumed by a thread; reported: received/lost, the achieved rate, the
  decode-plus-handoff latency (last byte received -> CRC, decode, Volume,
  newest-value slot -> consumer holds the Volume; median, p99, max) and the
  send-to-consume latency, and the RSS at start and end (and the peak
  sampled once a second);
- maximum rate: the sender sends as fast as TCP lets it for a few seconds;
  the volumes/s decoded and handed off is the sustainable rate;
- baseline: pyigtl decoding the same message (header parse + unpack) and its
  CRC (crcmod), against this codec, in the same process;
- fuzz: :func:`echoguide.stream.fuzz.fuzz_decoder` over 100,000 inputs.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import platform
import socket
import threading
import time

import numpy as np

__all__ = ["bench_stream"]


def _default_volume_message(seed, timestamp_s):
    from echoguide.sim import THESIS_PROBE
    from echoguide.stream.codec import volume_to_image
    from echoguide.volume import Volume

    nx, ny, nz = THESIS_PROBE.shape_xyz
    vox = np.random.default_rng(seed).integers(0, 256, (nz, ny, nx), dtype=np.uint8)
    return volume_to_image(Volume(vox, THESIS_PROBE.us_from_ijk, timestamp_s=timestamp_s), device_name="Image")


def _sender(port, rate_hz, duration_s, result):
    """Subprocess: send default volumes to 127.0.0.1:port at rate_hz (0: as fast as possible)."""
    import dataclasses

    from echoguide.stream.codec import encode_buffers
    from echoguide.stream.transport import _send_all

    sock = socket.create_connection(("127.0.0.1", port), timeout=10.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    base = [_default_volume_message(s, 0.0) for s in range(4)]
    n = 0
    t0 = time.perf_counter()
    try:
        while True:
            now = time.perf_counter()
            if now - t0 >= duration_s:
                break
            if rate_hz > 0:
                due = t0 + n / rate_hz
                if due > now:
                    time.sleep(due - now)
            msg = dataclasses.replace(base[n % 4], timestamp_s=time.time())  # send time, same clock as receiver
            _send_all(sock, encode_buffers(msg), time.monotonic() + 10.0)
            n += 1
    finally:
        result.value = n
        sock.close()


def _rss():
    try:
        import psutil

        return psutil.Process().memory_info().rss
    except ImportError:  # pragma: no cover
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _run_phase(rate_hz, duration_s, *, sample_rss=False):
    from echoguide.stream.sources import IgtlVolumeSource

    src = IgtlVolumeSource("127.0.0.1", 0, listen=True)
    handoff, e2e = [], []
    consumed = [0]
    rss = {"start": _rss(), "peak": 0}
    stop = threading.Event()
    first_last = [None, None]

    def consume():
        for item in src.received_volumes():
            t = time.perf_counter()
            handoff.append(t - item.received_s)
            e2e.append(time.time() - item.message.timestamp_s)
            consumed[0] += 1
            first_last[0] = first_last[0] or t
            first_last[1] = t

    def sampler():
        while not stop.wait(1.0):
            rss["peak"] = max(rss["peak"], _rss())

    th = threading.Thread(target=consume, daemon=True)
    th.start()
    if sample_rss:
        threading.Thread(target=sampler, daemon=True).start()
    ctx = mp.get_context("spawn")
    sent = ctx.Value("q", 0)
    proc = ctx.Process(target=_sender, args=(src.port, rate_hz, duration_s, sent), daemon=True)
    proc.start()
    proc.join(duration_s + 60.0)
    deadline = time.monotonic() + 5.0
    while src.received < sent.value and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.05)
    stop.set()
    received = src.received
    dropped = src.dropped
    src.close()
    th.join(5.0)
    rss["end"] = _rss()
    rss["peak"] = max(rss["peak"], rss["end"])
    span = (first_last[1] - first_last[0]) if consumed[0] > 1 else float("nan")
    return {"sent": int(sent.value), "received": received, "consumed": consumed[0], "dropped_stale": dropped,
            "lost": int(sent.value) - received, "rate_hz": round((consumed[0] - 1) / span, 1) if span > 0 else None,
            "handoff": np.array(handoff), "e2e": np.array(e2e), "rss": rss}


def _ms(a, q):
    return round(1e3 * float(np.percentile(a, q)), 3) if len(a) else None


def _baseline(n):
    from echoguide.stream.codec import decode, encode

    data = encode(_default_volume_message(0, 1.0))
    t_ours = []
    for _ in range(n):
        t0 = time.perf_counter()
        decode(data)
        t_ours.append(time.perf_counter() - t0)
    out = {"echoguide_decode_ms_median": _ms(t_ours, 50)}
    try:
        from pyigtl.messages import CRC64, MessageBase
    except ImportError:
        out["pyigtl"] = "not installed"
        return out
    t_py, t_crc = [], []
    for _ in range(n):  # as many decodes as echoguide's, of the same bytes
        t0 = time.perf_counter()
        fields = MessageBase.parse_header(data[:58])
        msg = MessageBase.create_message(fields["message_type"])
        msg.unpack(fields, data[58:])  # pyigtl does not check the CRC on receipt
        t1 = time.perf_counter()
        CRC64(data[58:])
        t_py.append(t1 - t0)
        t_crc.append(time.perf_counter() - t1)
    from echoguide.stream.codec import crc64

    t_any = []
    for _ in range(n):
        t0 = time.perf_counter()
        crc64(data[58:])
        t_any.append(time.perf_counter() - t0)
    out.update({"pyigtl_decode_ms_median": _ms(t_py, 50), "pyigtl_decode_plus_crcmod_ms_median":
                _ms(np.add(t_py, t_crc), 50), "crcmod_crc_ms_median": _ms(t_crc, 50),
                "anycrc_crc_ms_median": _ms(t_any, 50)})
    return out


def bench_stream(*, quick: bool = False) -> dict:
    """Run the streaming benchmark; ``quick`` shortens every phase to a smoke test (a few seconds)."""
    import numba

    from echoguide.sim import THESIS_PROBE
    from echoguide.stream.fuzz import fuzz_decoder

    duration = 1.0 if quick else 60.0
    sustained = _run_phase(25.0, duration, sample_rss=True)
    maxrate = _run_phase(0.0, 1.0 if quick else 5.0)
    fuzz = fuzz_decoder(2000 if quick else 100_000, seed=0)
    h, e = sustained["handoff"], sustained["e2e"]
    n_decode = 20 if quick else 200
    rss = sustained["rss"]
    return {
        "benchmark": "stream",
        "volume": {"shape_xyz": list(THESIS_PROBE.shape_xyz), "dtype": "uint8",
                   "bytes": int(np.prod(THESIS_PROBE.shape_xyz))},
        "sustained": {"target_rate_hz": 25.0, "seconds": duration, "sent": sustained["sent"],
                      "received": sustained["received"], "lost": sustained["lost"],
                      "dropped_stale": sustained["dropped_stale"], "rate_hz": sustained["rate_hz"],
                      "decode_handoff_ms_median": _ms(h, 50), "decode_handoff_ms_p99": _ms(h, 99),
                      "decode_handoff_ms_max": _ms(h, 100),
                      "send_to_consumer_ms_median": _ms(e, 50), "send_to_consumer_ms_p99": _ms(e, 99),
                      "rss_start_mb": round(rss["start"] / 2**20, 1), "rss_end_mb": round(rss["end"] / 2**20, 1),
                      "rss_peak_mb": round(rss["peak"] / 2**20, 1)},
        "max_rate": {"seconds": 1.0 if quick else 5.0, "sent": maxrate["sent"], "received": maxrate["received"],
                     "lost": maxrate["lost"], "dropped_stale": maxrate["dropped_stale"],
                     "volumes_per_s": maxrate["rate_hz"],
                     "decode_handoff_ms_median": _ms(maxrate["handoff"], 50),
                     "decode_handoff_ms_p99": _ms(maxrate["handoff"], 99)},
        "targets": {"decode_handoff_ms_p99": 2.0, "volumes_per_s": 200.0},
        "baseline": _baseline(n_decode),
        "baseline_config": {
            "implementation": "pyigtl MessageBase.parse_header + unpack (no CRC check on receipt), and with "
                              "crcmod's CRC-64 added (pyigtl's own CRC64); echoguide.stream.codec.decode (CRC "
                              "checked); anycrc (echoguide's CRC) alone",
            "message": {"type": "IMAGE", "header_version": 1, "shape_xyz": list(THESIS_PROBE.shape_xyz),
                        "dtype": "uint8"},
            "same_bytes": True, "repetitions": {"echoguide": n_decode, "pyigtl": n_decode, "anycrc": n_decode},
            "statistic": "median", "threads": 1,
            "transport_phases": "echoguide only (no peer transport is timed: pyigtl's server has no newest-value "
                                "hand-off to compare with)"},
        "fuzz": fuzz,
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numba": numba.__version__},
    }
