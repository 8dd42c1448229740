"""Plumbing shared by the pipeline's child processes (trackers, simulated scanner).

Spawned (never forked: the parent runs threads), one
:class:`multiprocessing.connection.Connection` each. Every wait is bounded;
a child that dies, stops answering or reports an exception raises the
caller's error class in the parent.
"""

from __future__ import annotations

import logging
import multiprocessing
import os

logger = logging.getLogger(__name__)


def spawn(target, args: tuple, name: str):
    """Start ``target(conn, *args, parent_pid)`` in a spawned daemon process; returns (process, connection)."""
    ctx = multiprocessing.get_context("spawn")
    conn, child = ctx.Pipe()
    proc = ctx.Process(target=target, args=(child, *args, os.getpid()), daemon=True, name=name)
    proc.start()
    child.close()
    return proc, conn


def send(conn, msg, error: type[Exception]) -> None:
    try:
        conn.send(msg)
    except (OSError, ValueError) as exc:
        raise error(f"child process unreachable: {exc}") from exc


def receive(proc, conn, timeout_s: float, what: str, error: type[Exception]) -> tuple:
    """The child's next message, waiting at most ``timeout_s``; its ``("error", text)`` raises ``error``."""
    try:
        if not conn.poll(timeout_s):
            raise error(f"{proc.name} did not answer ({what}) within {timeout_s:g} s")
        msg = conn.recv()
    except (EOFError, OSError) as exc:
        raise error(f"{proc.name} died ({what}; exit code {proc.exitcode})") from exc
    if msg[0] == "error":
        raise error(f"{proc.name} failed:\n{msg[1]}")
    return msg


def stop(children, timeout_s: float) -> None:
    """Ask each (process, connection) to stop, then terminate what does not; close the connections."""
    for _, conn in children:
        try:
            conn.send(("stop",))
        except (OSError, ValueError):
            pass
    for proc, conn in children:
        proc.join(timeout_s)
        if proc.is_alive():
            logger.warning("%s did not stop in %.1f s; terminating it", proc.name, timeout_s)
            proc.terminate()
            proc.join(timeout_s)
        conn.close()
