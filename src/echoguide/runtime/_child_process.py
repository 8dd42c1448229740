"""Plumbing shared by the runtime's child processes (trackers, simulated scanner).

Spawned (never forked: the parent runs threads), one
:class:`multiprocessing.connection.Connection` each. Every wait is bounded;
a child that dies, stops answering or reports an exception raises the
caller's error class in the parent.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import traceback
from multiprocessing import shared_memory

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
    """The child's next message, waiting at most ``timeout_s``; its ``("error", text)`` raises ``error``.

    A child that does not answer in time is terminated before ``error`` is raised: its late answer would
    otherwise be read as the answer to the next request, and a graceful stop would wait for it in vain.
    """
    try:
        if not conn.poll(timeout_s):
            proc.terminate()
            raise error(f"{proc.name} did not answer ({what}) within {timeout_s:g} s")
        msg = conn.recv()
    except (EOFError, OSError) as exc:
        raise error(f"{proc.name} died ({what}; exit code {proc.exitcode})") from exc
    if msg[0] == "error":
        raise error(f"{proc.name} failed:\n{msg[1]}")
    return msg


def free_block(shm: shared_memory.SharedMemory | None) -> None:
    """Close and unlink a shared-memory block the parent created (None: nothing to free)."""
    if shm is not None:
        shm.close()
        shm.unlink()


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


def serve(conn, parent_pid: int, start, handle) -> None:
    """A child's message loop, until ``("stop",)``, a closed connection or a dead parent.

    ``start()`` runs first (load, warm up) and returns the ``"ready"`` message
    to send. Every message but ``("stop",)`` and ``("shm", name, ...)`` (attach
    the parent's shared-memory block) goes to ``handle(msg, shm)``, which sends
    its own answers. An exception in either is sent back as ``("error",
    traceback)``; one in ``handle`` leaves the loop running.
    """
    # Ctrl-C in a terminal reaches the whole process group: the parent stops us (with "stop"), so a
    # child must not die first and have its loop report a dead child while shutting down
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    shm = None
    try:
        conn.send(start())
        while True:
            if not conn.poll(1.0):
                if os.getppid() != parent_pid:  # orphaned: the parent died without closing us
                    return
                continue
            msg = conn.recv()
            if msg[0] == "stop":
                return
            if msg[0] == "shm":
                if shm is not None:
                    shm.close()
                # the parent owns and unlinks the block (a spawned child shares the parent's
                # resource tracker, so attaching here registers nothing new)
                shm = shared_memory.SharedMemory(name=msg[1])
                continue
            try:
                handle(msg, shm)
            except Exception:
                conn.send(("error", traceback.format_exc()))
    except (EOFError, OSError, KeyboardInterrupt):
        return
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except OSError:
            pass
    finally:
        if shm is not None:
            shm.close()
