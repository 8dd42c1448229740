"""``python -m echoguide.web --source sim``: the viewer with the beating-heart simulator, no pipeline."""

from __future__ import annotations

import argparse
import logging
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m echoguide.web",
                                     description="Serve the live stereo viewer. --source sim streams the "
                                                 "beating-heart simulator (25 Hz) with ground-truth overlays.")
    parser.add_argument("--source", choices=["sim"], default="sim", help="volume source (default: sim)")
    parser.add_argument("--scene", default="beating-heart", help="simulated scene (default: beating-heart)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--host", default="127.0.0.1",
                        help="interface to bind (default 127.0.0.1; 0.0.0.0 exposes the stream to the network)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0: any free port)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--quiet", action="store_true", help="no metrics lines")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from echoguide.web.simulation import serve_simulation

    try:
        serve_simulation(host=args.host, port=args.port, scene=args.scene, seed=args.seed,
                         duration_s=args.duration, print_metrics=not args.quiet)
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
