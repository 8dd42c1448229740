"""Shared output plumbing of the experiments: output folders, figures, atomic writes, the thesis' figures."""

from __future__ import annotations

import importlib.resources
import io
import json
import os
import secrets
from pathlib import Path

__all__ = ["prepare_out_dir", "new_figure", "png_bytes", "write_bytes_atomic", "thesis_figures"]


def thesis_figures(section: str) -> dict:
    """One section of the thesis' figures shipped with echoguide (``echoguide/data/thesis_figures.json``)."""
    text = importlib.resources.files("echoguide").joinpath("data/thesis_figures.json").read_text("utf-8")
    data = json.loads(text)
    if section not in data:
        raise KeyError(f"no section {section!r} in the thesis figures (have {sorted(data)})")
    return data[section]


def prepare_out_dir(out_dir) -> Path:
    if not isinstance(out_dir, (str, os.PathLike)):
        raise TypeError(f"out_dir must be a str or os.PathLike, got {type(out_dir).__name__}")
    path = Path(out_dir)
    if str(out_dir) == "":
        raise ValueError("out_dir must not be empty")
    if path.exists() and not path.is_dir():
        raise ValueError(f"out_dir {str(path)!r} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"out_dir {str(path)!r} cannot be created: {exc}") from exc
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"out_dir {str(path)!r} is not writable")
    return path


def new_figure(w_in: float, h_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w_in, h_in), dpi=110, layout="constrained")


def png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a new temporary file beside ``path``, then ``os.replace`` it into place.

    The temporary file is created with mode 0o666 less the umask (like a plain
    ``open``), so the result has the usual permissions.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:
            continue
    else:  # pragma: no cover - 100 collisions of 48 random bits
        raise FileExistsError(f"cannot create a temporary file beside {path}")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
