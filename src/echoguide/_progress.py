"""Progress on stderr for the long commands (``--quiet`` turns it off; never on stdout, so ``--json`` stays clean).

:class:`Progress` is a tqdm line that is redrawn once a second, so that its
clock moves even while one step takes half a minute (a servo run, a
benchmark's 60 s phase): with a ``total`` a bar (runs, frequencies), without
one ``DESC: 00:23 elapsed (EXPECTED), STAGE``. Being a tqdm instance, it is
tidied by :func:`echoguide.cli._close_progress_bars` after an interruption.
"""

from __future__ import annotations

import sys
import threading

__all__ = ["Progress"]


class Progress:
    """A progress line on stderr for the duration of a ``with`` block.

    Parameters
    ----------
    desc : str
        What runs, e.g. ``"bench track"`` or ``"servo"``.
    total : int, optional
        Number of steps (a bar, advanced by :meth:`update`); None: elapsed time only.
    unit : str
        Name of a step.
    expected : str, optional
        Without ``total``: how long it usually takes, in words (shown in brackets).
    enabled : bool
        False: prints nothing (``--quiet``).
    interval_s : float
        Redraw interval (seconds).

    :meth:`stage` (also the instance itself, as a ``progress(text)`` callback) names the
    current phase.
    """

    def __init__(self, desc: str, *, total: int | None = None, unit: str = "it", expected: str | None = None,
                 enabled: bool = True, interval_s: float = 1.0):
        self.desc = desc
        self.total = total
        self.unit = unit
        self.expected = expected
        self.enabled = bool(enabled)
        self.interval_s = float(interval_s)
        self._bar = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Progress:
        if self.enabled:
            from tqdm import tqdm

            kw = {}
            if self.total is None:
                note = f" ({self.expected})" if self.expected else ""
                kw["bar_format"] = "{desc}: {elapsed} elapsed" + note.replace("{", "{{").replace("}", "}}") + "{postfix}"
            self._bar = tqdm(total=self.total, desc=self.desc, unit=self.unit, file=sys.stderr, dynamic_ncols=True,
                             **kw)
            self._thread = threading.Thread(target=self._tick, name="progress", daemon=True)
            self._thread.start()
        return self

    def _tick(self) -> None:
        while not self._stop.wait(self.interval_s):
            bar = self._bar
            if bar is None:
                return
            try:
                bar.refresh()
            except Exception:  # a bar closed under us (an interruption's clean-up)
                return

    def update(self, n: int = 1) -> None:
        """``n`` more steps done."""
        if self._bar is not None:
            self._bar.update(n)

    def stage(self, text: str) -> None:
        """Show ``text`` as the current phase."""
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=True)

    __call__ = stage

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        bar, self._bar = self._bar, None
        if bar is not None:
            bar.close()
