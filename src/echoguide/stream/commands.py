"""The ``echoguide serve`` and ``echoguide record`` subcommands."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from echoguide.stream.codec import DEFAULT_MAX_BODY_BYTES, DEFAULT_PORT

logger = logging.getLogger(__name__)

__all__ = ["add_commands"]

_SOURCE_HELP = ("igtl://HOST:PORT (connect out to a sender, e.g. PLUS), igtl://HOST:PORT?listen "
                "(listen for senders; empty host = 127.0.0.1), or FILE.seq.nrrd (play a recording back)")


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in [0, 65535], got {v}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _logging(quiet: bool) -> None:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING if quiet else logging.INFO,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _cmd_serve(args) -> int:
    from echoguide.stream.serve import TrackingServer

    _logging(args.quiet)
    server = TrackingServer(args.host, args.port, source=args.source, coordinates=args.coordinates,
                            realtime=not args.fast, wait_client=args.wait_client, loop=args.loop,
                            max_body_bytes=int(args.max_body_mb * 2**20),
                            accept_zero_crc=args.accept_zero_crc, max_clients=args.max_clients)
    if server.mode == "connect":
        print(f"echoguide serve: connecting to {args.source} (reconnecting with backoff)", flush=True)
    else:
        playing = ""
        if server.mode == "playback":
            playing = f", playing {args.source}" + (" once a client is connected" if args.wait_client else "")
        print(f"echoguide serve: listening on {server.host}:{server.port}{playing}", flush=True)
    stats = server.run(max_volumes=args.max_volumes, duration_s=args.seconds)
    result = stats.as_dict()
    print(json.dumps(result) if args.json else "echoguide serve: " + json.dumps(result, indent=2), flush=True)
    return 0


def _cmd_record(args) -> int:
    from echoguide.stream.recorder import record_source
    from echoguide.stream.sources import open_source

    _logging(args.quiet)
    if not args.out.lower().endswith(".seq.nrrd"):
        raise ValueError(f"--out must end with .seq.nrrd, got {args.out!r}")
    if args.frames is None and args.seconds is None:
        print("echoguide record: recording until Ctrl-C", file=sys.stderr, flush=True)
    source = open_source(args.source, realtime=not args.fast)

    def progress(n):
        if not args.quiet and n % 25 == 0:
            print(f"\r  {n} volumes", end="", file=sys.stderr, flush=True)

    with source:
        result = record_source(source, args.out, n_frames=args.frames, duration_s=args.seconds, track=args.track,
                               progress=progress)
    if not args.quiet:
        print(file=sys.stderr)
    if result["path"] is None:
        raise ValueError("no volume was received; nothing written")
    print(json.dumps(result) if args.json else f"echoguide record: {result['frames']} volumes -> {result['path']} "
          f"(skipped {result['skipped']}, dropped {result['dropped']}, {result['seconds']} s)", flush=True)
    return 0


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
    s.add_argument("--source", help=_SOURCE_HELP)
    s.add_argument("--coordinates", choices=("ras", "lps"), default="ras",
                   help="wire convention of the poses: ras (default, what 3D Slicer shows correctly) or lps "
                        "(x and y negated)")
    s.add_argument("--max-volumes", type=_positive_int, help="exit after tracking this many volumes")
    s.add_argument("--seconds", type=_positive_float, help="exit after this many seconds")
    s.add_argument("--max-clients", type=_positive_int, default=8)
    s.add_argument("--max-body-mb", type=_positive_float, default=DEFAULT_MAX_BODY_BYTES / 2**20,
                   help=f"largest accepted message body in MiB (default {DEFAULT_MAX_BODY_BYTES / 2**20:g}: "
                        "a 512^3 uint16 volume)")
    s.add_argument("--accept-zero-crc", action="store_true",
                   help="accept messages whose CRC field is 0 (senders that do not compute it)")
    s.add_argument("--fast", action="store_true", help="playback: as fast as possible instead of the recorded rate")
    s.add_argument("--wait-client", action=argparse.BooleanOptionalAction, default=True,
                   help="playback: start playing when a first client connects (default; --no-wait-client: at once)")
    s.add_argument("--loop", action="store_true", help="playback: start over at the end instead of exiting")
    s.add_argument("--json", action="store_true", help="print the final statistics as one JSON line")
    s.add_argument("--quiet", action="store_true", help="log warnings only")
    s.set_defaults(func=_cmd_serve)

    r = subparsers.add_parser("record", help="record a live OpenIGTLink stream to FILE.seq.nrrd + JSON sidecar",
                              description="Record volumes (and the sender's TRANSFORMs, receive times and, with "
                                          "--track, tracked poses) to a Slicer .seq.nrrd plus a .seq.json sidecar. "
                                          "Stops after --frames/--seconds or on Ctrl-C; what was recorded is kept.")
    r.add_argument("--source", required=True, help=_SOURCE_HELP)
    r.add_argument("--out", required=True, help="FILE.seq.nrrd")
    r.add_argument("--frames", type=_positive_int)
    r.add_argument("--seconds", type=_positive_float)
    r.add_argument("--track", action="store_true", help="also track instrument and target and store the poses")
    r.add_argument("--fast", action="store_true", help="recording sources: as fast as possible")
    r.add_argument("--json", action="store_true")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_cmd_record)
