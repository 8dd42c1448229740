"""Argument types and checks of the ``echoguide`` command line, with messages in the user's terms.

Every check runs before a command starts its work: the ``type=`` callables
below while argparse reads the arguments, :func:`check_new_file` and
:func:`check_out_dir` (which need ``--force``) first thing in each command.
A failed check exits with status 2 and one line naming the option, its unit
and the allowed range, e.g. ``echoguide demo: error: --imaging-delay-ms must
be >= 0 (ms), got -5``.

Scene names are one set everywhere (:data:`SCENE_NAMES`); older spellings
are accepted as aliases (:data:`SCENE_ALIASES`).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import secrets
from pathlib import Path

__all__ = ["ArgumentParser", "HelpFormatter", "UsageError", "number", "positive_float", "non_negative_float",
           "positive_int", "non_negative_int", "port", "seed", "writable_dir", "writable_file", "existing_file",
           "existing_dir", "json_file", "igtl_source", "scene", "check_new_file", "check_out_dir",
           "check_listen_address", "instrument", "add_instrument_option",
           "default_out_dir", "SCENE_NAMES", "SCENE_ALIASES"]

SCENE_NAMES = ("beating-heart", "servo-tank", "tank")
"""The scenes, as :func:`echoguide.sim.make_scene` names them: the beating heart (chapter 4 clinical
scene), the chapter 4 servo tank (X target on a cam) and the chapter 3 static tank (Fig. 3.5 protocol)."""

SCENE_ALIASES = {"heart": "beating-heart"}
"""Older spellings accepted everywhere (``echoguide demo --scene tank`` is the servo tank: see ``demo``)."""


class UsageError(Exception):
    """A bad argument found after parsing (e.g. an existing output without ``--force``): exit status 2."""


class HelpFormatter(argparse.HelpFormatter):
    """Shows ``(default: X)`` after every option's help unless the help already names its default.

    Flags (``store_true``) and options without a default (None) show none.
    """

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or "%(default)" in text:
            return text
        if action.default is None or action.default is argparse.SUPPRESS or isinstance(action.default, bool):
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        default = action.default
        if isinstance(default, (list, tuple)):
            default = " ".join(map(str, default))
        return f"{text} (default: {str(default).replace('%', '%%')})"


class RawDescriptionHelpFormatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """:class:`HelpFormatter` that keeps the description's line breaks (a list, one item a line)."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors in the user's terms and :class:`HelpFormatter`.

    ``argument --x: must be >= 0 (ms), got -5`` reads ``--x must be >= 0 (ms), got -5``; the usage
    block is left out (``--help`` shows it) so that an error is one line.
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but unrecognised arguments are reported by the (sub)command that was given them."""
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            self._innermost(ns).error(f"unrecognized arguments: {' '.join(extras)}")
        return ns

    def _innermost(self, ns) -> argparse.ArgumentParser:
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                sub = action.choices.get(getattr(ns, action.dest, None) or "")
                if sub is not None:
                    return sub._innermost(ns) if isinstance(sub, ArgumentParser) else sub
        return self

    def error(self, message: str):
        m = re.match(r"argument ([^:]+): (must .*)", message, re.S)
        if m:
            message = f"{m.group(1).split('/')[0]} {m.group(2)}"
        m = re.match(r"argument ([^:]+): (.+?\.(?:toml|json): .*)", message, re.S)  # a file's own problem
        if m:
            message = f"{m.group(1).split('/')[0]} {m.group(2)}"
        m = re.match(r"argument ([^:]+): invalid choice: (.*) \(choose from (.*)\)$", message, re.S)
        if m:
            choices = ", ".join(c.strip().strip("'") for c in m.group(3).split(","))
            message = f"{m.group(1).split('/')[0]} must be one of {choices}, got {m.group(2).strip(chr(39))}"
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _g(v: float) -> str:
    return f"{v:g}"


def number(unit: str | None = None, *, gt: float | None = None, ge: float | None = None,
           le: float | None = None, lt: float | None = None, integer: bool = False):
    """A ``type=`` callable: a finite number (``integer``: a whole number) within the given bounds.

    ``unit`` is named in the message, e.g. ``must be > 0 (s), got 0``.
    """
    u = f" ({unit})" if unit else ""

    def parse(text: str):
        kind = "an integer" if integer else "a number"
        try:
            v = int(text) if integer else float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {kind}{u}, got {text!r}") from None
        if not integer and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number{u}, got {text}")
        low = (ge, "[") if ge is not None else (gt, "(") if gt is not None else None
        high = (le, "]") if le is not None else (lt, ")") if lt is not None else None
        ok = ((ge is None or v >= ge) and (gt is None or v > gt) and (le is None or v <= le)
              and (lt is None or v < lt))
        if not ok:
            if low and high:
                bound = f"in {low[1]}{_g(low[0])}, {_g(high[0])}{high[1]}"
            elif low:
                bound = f"{'>=' if low[1] == '[' else '>'} {_g(low[0])}"
            else:
                bound = f"{'<=' if high[1] == ']' else '<'} {_g(high[0])}"
            raise argparse.ArgumentTypeError(f"must be {'an integer ' if integer else ''}{bound}{u}, got {text}")
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse


def positive_float(unit: str | None = None):
    return number(unit, gt=0.0)


def non_negative_float(unit: str | None = None):
    return number(unit, ge=0.0)


def positive_int(unit: str | None = None):
    return number(unit, ge=1, integer=True)


def non_negative_int(unit: str | None = None):
    return number(unit, ge=0, integer=True)


port = number(ge=0, le=65535, integer=True)
"""A TCP port number in [0, 65535] (0: any free one, where an option says so)."""

seed = number(ge=0, integer=True)
"""A random seed: a non-negative integer."""


def _write_problem(folder: Path) -> str | None:
    """Why files cannot be created in ``folder`` (an existing folder), or None: a probe file is created and removed."""
    probe = folder / f".echoguide-write-test-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        return f"{folder} is not writable ({exc.strerror or exc})"
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError:
        pass
    return None


def folder_problem(path: Path) -> str | None:
    """Why ``path`` cannot be used as an output folder (nothing is created), or None."""
    if path.exists():
        if not path.is_dir():
            return f"{path} exists and is not a folder"
        return _write_problem(path)
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"{path} cannot be created: {parent} is not a folder"
    return _write_problem(parent)


def writable_dir(text: str) -> Path:
    """A ``type=`` callable: an output folder that exists and is writable, or can be created (none is created)."""
    if not text:
        raise argparse.ArgumentTypeError("must be a folder name, got ''")
    path = Path(text)
    problem = folder_problem(path)
    if problem:
        raise argparse.ArgumentTypeError(f"must be a writable folder: {problem}")
    return path


def writable_file(suffix: str | None = None):
    """A ``type=`` callable: an output file (ending in ``suffix``) whose folder is, or can be, written."""

    def parse(text: str) -> Path:
        path = Path(text)
        if suffix is not None and not path.name.lower().endswith(suffix):
            raise argparse.ArgumentTypeError(f"must be a file name ending in {suffix}, got {text}")
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"must be a file name, got the folder {text}")
        problem = folder_problem(path.parent if str(path.parent) else Path("."))
        if problem:
            raise argparse.ArgumentTypeError(f"must be in a writable folder: {problem}")
        return path

    parse.__name__ = "file name"
    return parse


def existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"must be an existing file, got {text}"
                                         + (" (a folder)" if path.is_dir() else " (not found)"))
    return path


def existing_dir(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"must be an existing folder, got {text}"
                                         + (" (a file)" if path.exists() else " (not found)"))
    return path


def json_file(text: str) -> Path:
    """A ``type=`` callable: an existing file that holds JSON (the file is read once here to check it)."""
    import json

    path = existing_file(text)
    try:
        json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise argparse.ArgumentTypeError(f"must be a JSON file, got {text} (not UTF-8 text)") from None
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"must be a JSON file, got {text} ({exc.msg} at line {exc.lineno} "
                                         f"column {exc.colno})") from None
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"must be a readable file, got {text} ({exc.strerror or exc})") from None
    return path


def instrument(text: str):
    """A ``type=`` callable: a shipped instrument's name or an instrument description file, loaded and checked.

    Returns the :class:`~echoguide.instruments.InstrumentDescription`. A malformed file is one line
    naming the file and its field: ``--instrument tool.toml: markers.rings[1].offset_mm must be > ...``.
    """
    from echoguide.instruments import SHIPPED, InstrumentFileError, load_instrument

    if text not in SHIPPED and Path(text).suffix.lower() not in (".toml", ".json"):
        raise argparse.ArgumentTypeError(f"must be {', '.join(SHIPPED)} or a FILE.toml / FILE.json, got {text}")
    try:
        return load_instrument(text)
    except InstrumentFileError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_instrument_option(parser, *, default: str | None = "anchor-driver", default_help: str | None = None,
                          note: str = "") -> None:
    """Add ``--instrument NAME|FILE`` (:func:`instrument`): the instrument description the trackers use.

    ``default``: a shipped name (argparse loads it like a given value) or None, then described by
    ``default_help``; ``note``: said after the option's help (e.g. which other option it needs).
    """
    from echoguide.instruments import SHIPPED

    text = (f"the instrument tracked: a shipped description ({', '.join(SHIPPED)}) or an instrument "
            "description FILE.toml / FILE.json (diameter, length, markers; schema in the README)")
    if note:
        text += f"; {note}"
    if default_help:
        text += f" (default: {default_help})"
    parser.add_argument("--instrument", type=instrument, default=default, metavar="NAME|FILE", help=text)


def igtl_source(*, playback: bool = True):
    """A ``type=`` callable: ``igtl://HOST:PORT``, ``igtl://HOST:PORT?listen`` (port required) or, with
    ``playback``, an existing ``FILE.seq.nrrd``."""
    forms = "igtl://HOST:PORT, igtl://HOST:PORT?listen" + (" or FILE.seq.nrrd" if playback else "")

    def parse(text: str) -> str:
        if text.startswith("igtl://"):
            from echoguide.stream.sources import parse_igtl_spec

            import urllib.parse

            try:
                u = urllib.parse.urlsplit(text)
                has_port = u.port is not None
            except ValueError:
                has_port = True  # parse_igtl_spec names the bad port
            if not has_port:
                raise argparse.ArgumentTypeError(f"must name a port ({forms}), got {text}")
            try:
                parse_igtl_spec(text)
            except ValueError as exc:
                raise argparse.ArgumentTypeError(f"must be {forms}: {exc}") from None
            return text
        if playback and text.lower().endswith(".nrrd"):
            if not Path(text).is_file():
                raise argparse.ArgumentTypeError(f"must be an existing recording, got {text} (not found)")
            return text
        raise argparse.ArgumentTypeError(f"must be {forms}, got {text}")

    parse.__name__ = "source"
    return parse


def scene(names=SCENE_NAMES, aliases=None):
    """A ``type=`` callable: one of ``names`` or an alias of one (returns the canonical name)."""
    aliases = dict(SCENE_ALIASES if aliases is None else aliases)

    def parse(text: str) -> str:
        name = aliases.get(text, text)
        if name not in names:
            spelled = ", ".join(names)
            old = ", ".join(f"{a} = {n}" for a, n in aliases.items() if n in names)
            raise argparse.ArgumentTypeError(f"must be one of {spelled}{f' (or {old})' if old else ''}, got {text}")
        return name

    parse.__name__ = "scene"
    return parse


def check_listen_address(host: str, port: int) -> None:
    """Refuse (:class:`UsageError`) a ``--host`` / ``--port`` pair that cannot be listened on now."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise UsageError(f"--host {host} is not an address of this machine ({exc.strerror or exc})") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as sock:
        if os.name != "nt":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers bind
        try:
            sock.bind(addr)
        except OSError as exc:
            raise UsageError(f"--port {port} on {host} cannot be listened on ({exc.strerror or exc}); "
                             "choose another, or 0 for a free one") from None


def check_new_file(option: str, path: Path, force: bool) -> None:
    """Refuse to replace an existing file unless ``force`` (:class:`UsageError`)."""
    path = Path(path)
    if path.exists() and not force:
        raise UsageError(f"{option} {path} exists; pass --force to replace it")


def check_out_dir(option: str, path: Path, force: bool, *, files=None) -> None:
    """Refuse an output folder that already holds files unless ``force`` (:class:`UsageError`).

    ``files``: only these names count (a folder shared with other outputs); default: anything in it.
    """
    problem = folder_problem(path)
    if problem:
        raise UsageError(f"{option} must be a writable folder: {problem}")
    if force or not path.is_dir():
        return
    if files is None:
        taken = sorted(p.name for p in path.iterdir())
    else:
        taken = [f for f in files if (path / f).exists()]
    if taken:
        shown = ", ".join(taken[:3]) + (f" and {len(taken) - 3} more" if len(taken) > 3 else "")
        raise UsageError(f"{option} {path} already holds {shown}; pass --force to write into it anyway, "
                         "or choose another folder")


def default_out_dir(name: str, root: Path = Path("echoguide-out"), *, files=None) -> Path:
    """``root/name`` if it is free, else the first free ``root/name-2``, ``root/name-3``, ...

    Free: absent or empty (``files``: none of these names in it). So a default output never
    overwrites an earlier run's.
    """
    def free(p: Path) -> bool:
        if not p.exists():
            return True
        if not p.is_dir():
            return False
        if files is None:
            return not any(p.iterdir())
        return not any((p / f).exists() for f in files)

    candidate = root / name
    n = 2
    while not free(candidate):
        candidate = root / f"{name}-{n}"
        n += 1
    return candidate
