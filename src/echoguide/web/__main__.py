"""``python -m echoguide.web --source sim``: the viewer with a simulated scene streaming into it, no pipeline.

Arguments are checked as ``echoguide``'s are (:mod:`echoguide._cli_args`): a bad one exits with
status 2 and one line; ``--scene`` takes the same names as ``echoguide simulate``
(:data:`echoguide._cli_args.SCENE_NAMES`, ``heart`` for ``beating-heart``).
"""

from __future__ import annotations

import logging
import sys

from echoguide import _cli_args as A


def build_parser() -> A.ArgumentParser:
    parser = A.ArgumentParser(prog="python -m echoguide.web",
                              description="Serve the live stereo viewer. --source sim streams a simulated scene "
                                          "(25 Hz) with ground-truth overlays. Ctrl-C stops.")
    parser.add_argument("--source", choices=["sim"], default="sim", help="volume source (default: sim)")
    parser.add_argument("--scene", type=A.scene(), default="beating-heart",
                        help=f"simulated scene: {', '.join(A.SCENE_NAMES)} (default: beating-heart; heart: its "
                             "old spelling)")
    parser.add_argument("--seed", type=A.seed, default=0, help="scene and speckle seed")
    parser.add_argument("--host", default="127.0.0.1",
                        help="interface to bind (default 127.0.0.1; 0.0.0.0 exposes the stream to the network)")
    parser.add_argument("--port", type=A.port, default=8000, help="TCP port (default 8000; 0: any free port)")
    parser.add_argument("--duration", type=A.positive_float("s"), default=None, metavar="S",
                        help="stop after S seconds (default: run until Ctrl-C)")
    parser.add_argument("--quiet", action="store_true", help="no metrics lines")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from echoguide.web.simulation import serve_simulation

    try:
        serve_simulation(host=args.host, port=args.port, scene=args.scene, seed=args.seed,
                         duration_s=args.duration, print_metrics=not args.quiet)
    except OSError as exc:
        print(f"python -m echoguide.web: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
