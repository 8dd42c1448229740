"""The ``echoguide serve`` and ``echoguide record`` subcommands."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import logging
import sys
import threading
import time

from echoguide import _cli_args as cli_args
from echoguide.stream.codec import DEFAULT_MAX_BODY_BYTES, DEFAULT_PORT

logger = logging.getLogger(__name__)

__all__ = ["add_commands"]

_SOURCE_HELP = ("igtl://HOST:PORT (connect out to a sender, e.g. PLUS), igtl://HOST:PORT?listen "
                "(listen for senders; empty host = 127.0.0.1), or FILE.seq.nrrd (play a recording back); "
                "the port is required")

# the argument types, shared with echoguide.cli (echoguide._cli_args): messages name the option, unit and range
_port = cli_args.port
_positive_int = cli_args.positive_int()
_positive_float = cli_args.positive_float()


def _logging(quiet: bool) -> None:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING if quiet else logging.INFO,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")


class _ServeStatus:
    """Status lines for ``serve`` on stderr (waiting for a client, who connected or left, connecting out),
    read from the server's public state a few times a second by a thread of its own."""

    def __init__(self, server, status, *, interval_s: float = 0.2, retry_line_s: float = 2.0):
        self.server, self.status = server, status
        self.interval_s, self.retry_line_s = interval_s, retry_line_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="serve-status", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        ep, status = self.server.endpoint, self.status
        where = f"{ep.host}:{ep.port}"
        if self.server.mode == "connect":
            status(f"connecting to {where} (OpenIGTLink)...")
        else:
            status(f"waiting for a client on {where} (OpenIGTLink)...")
        peers: set = set()
        failed, last_line = 0, float("-inf")
        while not self._stop.wait(self.interval_s):
            now_peers = {c.peer for c in ep.connections}
            for peer in sorted(now_peers - peers):
                status(f"connected to {where}" if self.server.mode == "connect" else f"client connected from {peer}")
            for peer in sorted(peers - now_peers):
                if self.server.mode == "connect":
                    status(f"connection to {where} closed; reconnecting...")
                else:
                    status(f"client {peer} disconnected" + ("" if now_peers else "; waiting for a client..."))
            peers = now_peers
            attempts = getattr(ep, "failed_attempts", 0)
            if attempts > failed and not peers and time.monotonic() - last_line >= self.retry_line_s:
                last_line = time.monotonic()
                status(f"connecting to {where}... no answer yet ({attempts} attempt{'s' if attempts > 1 else ''}), "
                       "retrying")
            failed = attempts


def _cmd_serve(args) -> int:
    from echoguide.stream.serve import TrackingServer

    _logging(args.quiet)
    server = TrackingServer(args.host, args.port, source=args.source, coordinates=args.coordinates,
                            realtime=not args.fast, wait_client=args.wait_client, loop=args.loop,
                            max_body_bytes=int(args.max_body_mb * 2**20),
                            accept_zero_crc=args.accept_zero_crc, max_clients=args.max_clients,
                            instrument=args.instrument)
    if server.mode == "connect":
        print(f"echoguide serve: connecting to {args.source} (reconnecting with backoff)", flush=True)
    else:
        playing = ""
        if server.mode == "playback":
            playing = f", playing {args.source}" + (" once a client is connected" if args.wait_client else "")
        print(f"echoguide serve: listening on {server.host}:{server.port}{playing}", flush=True)
    def status(text: str) -> None:
        print(f"echoguide serve: {text}", file=sys.stderr, flush=True)

    with contextlib.nullcontext() if args.quiet else _ServeStatus(server, status):
        stats = server.run(max_volumes=args.max_volumes, duration_s=args.seconds)
    result = stats.as_dict()
    print(json.dumps(result) if args.json else "echoguide serve: " + json.dumps(result, indent=2), flush=True)
    return 0


def _cmd_record(args) -> int:
    from echoguide import io
    from echoguide.stream.recorder import record_source
    from echoguide.stream.sources import connection_status, open_source, waiting_line

    cli_args.check_new_file("--out", args.out, args.force)
    cli_args.check_new_file("--out", io.sidecar_path(args.out), args.force)
    if args.instrument is not None and not args.track:
        raise cli_args.UsageError("--instrument: only with --track (it is the instrument --track looks for)")
    _logging(args.quiet)

    def status(text: str) -> None:
        if not args.quiet:
            print(f"echoguide record: {text}", file=sys.stderr, flush=True)

    if args.frames is None and args.seconds is None:
        status("recording until Ctrl-C")
    shown = [0]
    seen = {"dropped": 0, "t": None, "busy_s": 0.0}  # the source's count while recording, the longest busy spell

    def progress(n):
        now, dropped = time.monotonic(), int(getattr(source, "dropped", 0))
        if dropped > seen["dropped"] and seen["t"] is not None:  # replaced while this volume was being handled
            seen["busy_s"] = max(seen["busy_s"], now - seen["t"])
        seen["dropped"], seen["t"] = dropped, now
        if not args.quiet and n % 25 == 0:
            shown[0] = n
            print(f"\r  {n} volumes", end="", file=sys.stderr, flush=True)

    source = None
    try:
        source = open_source(args.source, realtime=not args.fast, **connection_status(args.source, status))
        line = waiting_line(source)
        if line:
            status(line)
        result = record_source(source, str(args.out), n_frames=args.frames, duration_s=args.seconds,
                               track=args.track, progress=progress, instrument=args.instrument)
    except KeyboardInterrupt:  # before the recording loop took over (still connecting), or while closing
        if os.path.exists(args.out):
            raise
        result = {"path": None, "interrupted": True}
    finally:
        if source is not None:
            source.close()
    if shown[0]:
        print(file=sys.stderr)
    if result["path"] is None:
        if result.get("interrupted"):
            status("stopped before any volume was received; nothing written")
            return 0  # the exit status says how it was stopped (echoguide.cli.main)
        raise ValueError("no volume was received; nothing written")
    # the source keeps receiving while the file is finished: those volumes came after the recording stopped
    result["arrived_after_stop"] = max(0, int(result["dropped"]) - seen["dropped"])
    result["dropped"] = seen["dropped"]
    rate = getattr(source, "measured_rate_hz", None)
    result["dropped_reason"] = drop_reason(seen["dropped"], busy_s=seen["busy_s"],
                                           interval_s=None if not rate else 1.0 / rate, track=args.track)
    result["skipped_reason"] = SKIPPED_REASON if result["skipped"] else None
    if args.json:
        print(json.dumps(result), flush=True)
    else:
        def count(n, reason):
            return f"{n}" + (f" ({reason})" if n else "")

        print(f"echoguide record: {result['frames']} volumes -> {result['path']} in {result['seconds']} s; "
              f"skipped {count(result['skipped'], SKIPPED_REASON)}, dropped "
              f"{count(result['dropped'], result['dropped_reason'])}", flush=True)
    return 0


SKIPPED_REASON = "their geometry differs from the first volume's; a sequence file holds one geometry"


def drop_reason(dropped: int, *, busy_s: float, interval_s: float | None, track: bool) -> str | None:
    """Why ``record`` dropped volumes, in the user's terms (None: none dropped).

    The source hands the recorder the newest volume only: a volume is dropped when a newer one arrives
    before the recorder has taken it, i.e. while the recorder is still busy with the previous one
    (``busy_s``: its longest such spell; ``interval_s``: the sender's interval between volumes).
    """
    if not dropped:
        return None
    work = "tracking and writing" if track else "writing"
    every = "" if interval_s is None else f", while volumes came every {1e3 * interval_s:.0f} ms"
    busy = f" up to {1e3 * busy_s:.0f} ms" if busy_s > 0 else ""
    cause = "tracking is slower than the stream" if track else "the disk or the CPU was slower than the stream"
    return (f"{cause}: {work} one volume took{busy}{every}, and only the newest volume is kept")


def add_commands(subparsers) -> None:
    """Register ``serve`` and ``record`` on the ``echoguide`` argument parser's subparsers."""
    s = subparsers.add_parser(
        "serve", help="OpenIGTLink tracking server: answer each IMAGE with instrument/target TRANSFORMs and STATUS",
        description="Listen for OpenIGTLink senders (PLUS, a scanner, pyigtl) and answer each IMAGE with the "
                    "InstrumentToUS and TargetToUS TRANSFORMs and a TrackingStatus STATUS. --source igtl://HOST:PORT "
                    "connects out to a sender instead; --source FILE.seq.nrrd plays a recording back and "
                    "broadcasts its IMAGEs and poses to every connected client (e.g. 3D Slicer), stamped with "
                    "absolute times. GET_, STT_ and STP_ queries are answered in every mode.")
    s.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1; 0.0.0.0 exposes "
                                                        "the server to the network)")
    s.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"listen port (default {DEFAULT_PORT}; 0: any)")
    s.add_argument("--source", type=cli_args.igtl_source(), help=_SOURCE_HELP + " (default: none, listen only)")
    s.add_argument("--coordinates", choices=("ras", "lps"), default="ras",
                   help="numbers of the TRANSFORMs sent (and, playing a recording, of its IMAGEs, labelled "
                        "accordingly): ras (default: RAS; 3D Slicer, which reads every message as RAS, shows the "
                        "poses on the sender's images, and a played recording where it shows the file loaded "
                        "from disk) or lps (LPS, the numbers a recording holds: for receivers that honour the "
                        "IMAGE's coordinate field; Slicer would show them rotated 180 degrees about S). Received "
                        "IMAGEs are read by their own coordinate field")
    s.add_argument("--max-volumes", type=_positive_int, metavar="N",
                   help="exit after tracking this many volumes (default: no limit)")
    s.add_argument("--seconds", type=cli_args.positive_float("s"), metavar="S",
                   help="exit after this many seconds (default: run until Ctrl-C)")
    s.add_argument("--max-clients", type=_positive_int, default=8, metavar="N",
                   help="further clients are refused")
    s.add_argument("--max-body-mb", type=_positive_float, default=DEFAULT_MAX_BODY_BYTES / 2**20,
                   help=f"largest accepted message body in MiB (default {DEFAULT_MAX_BODY_BYTES / 2**20:g}: "
                        "a 512^3 uint16 volume); a client sending a larger one gets a STATUS saying so (code 11, "
                        "MessageTooLarge) and is disconnected")
    s.add_argument("--accept-zero-crc", action="store_true",
                   help="accept messages whose CRC field is 0 (senders that do not compute it)")
    s.add_argument("--fast", action="store_true", help="playback: as fast as possible instead of the recorded rate")
    s.add_argument("--wait-client", action=argparse.BooleanOptionalAction, default=True,
                   help="playback: start playing when a first client connects (default; --no-wait-client: at once)")
    s.add_argument("--loop", action="store_true", help="playback: start over at the end instead of exiting")
    cli_args.add_instrument_option(s)
    s.add_argument("--json", action="store_true", help="print the final statistics as one JSON line")
    s.add_argument("--quiet", action="store_true", help="no status lines; log warnings only")
    s.set_defaults(func=_cmd_serve)

    r = subparsers.add_parser("record", help="record a live OpenIGTLink stream to FILE.seq.nrrd + JSON sidecar",
                              description="Record volumes (and the sender's TRANSFORMs, receive times and, with "
                                          "--track, tracked poses) to a Slicer .seq.nrrd plus a .seq.json sidecar. "
                                          "Stops after --frames/--seconds or on Ctrl-C; what was recorded is kept.")
    r.add_argument("--source", type=cli_args.igtl_source(), required=True, help=_SOURCE_HELP)
    r.add_argument("--out", type=cli_args.writable_file(".seq.nrrd"), required=True, metavar="FILE",
                   help="FILE.seq.nrrd (refused if it exists, unless --force)")
    r.add_argument("--force", action="store_true", help="replace an existing --out file and its sidecar")
    r.add_argument("--frames", type=cli_args.positive_int("volumes"), metavar="N",
                   help="stop after this many volumes (default: no limit)")
    r.add_argument("--seconds", type=cli_args.positive_float("s"), metavar="S",
                   help="stop after this many seconds (default: no limit; without --frames either, Ctrl-C stops)")
    r.add_argument("--track", action="store_true", help="also track instrument and target and store the poses")
    cli_args.add_instrument_option(r, default=None, default_help="anchor-driver", note="only with --track")
    r.add_argument("--fast", action="store_true", help="recording sources: as fast as possible")
    r.add_argument("--json", action="store_true", help="print the result as one JSON line")
    r.add_argument("--quiet", action="store_true", help="no progress or status lines; log warnings only")
    r.set_defaults(func=_cmd_record)
