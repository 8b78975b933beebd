"""What a run prints: plain log lines in files, no noise the library itself causes.

TorchRL's console handler colours every line with ANSI escapes, which land
verbatim in log files (``nohup ... > run.log``); :func:`plain_logs` swaps its
formatter for a plain one when the stream is not a terminal. Noise from
dependencies that the library triggers is silenced where it is triggered
(:data:`BCLOSS_ANNOTATION_WARNING`, the text encoder's weight-loading bar), never
with a blanket filter. :func:`progress_bar` is tqdm on a terminal and a plain line
every few seconds elsewhere (:class:`PlainProgress`), so a log file gets no
carriage-return updates.
"""

from __future__ import annotations

import logging
import math
import sys
import time

__all__ = [
    "plain_logs",
    "BCLOSS_ANNOTATION_WARNING",
    "StageLines",
    "progress_bar",
    "PlainProgress",
]

#: TorchRL 0.15's ``BCLoss.__init__`` warns about its own ``target_actor_network_params``
#: attribute ("wasn't part of the annotations", ~900 characters) on every construction;
#: nothing a caller can change, so the trainer filters exactly this message there.
BCLOSS_ANNOTATION_WARNING = r"The name target_actor_network_params wasn't part of the annotations"


def plain_logs(force: bool = False) -> None:
    """Uncoloured TorchRL log lines when stdout is not a terminal (or ``force``)."""
    if not force and sys.stdout.isatty():
        return
    plain = logging.Formatter("%(asctime)s [%(name)s][%(levelname)s] %(message)s")
    for handler in logging.getLogger("torchrl").handlers:
        handler.setFormatter(plain)


class StageLines:
    """Plain progress lines for runs without a bar (``--no-progress``, log files of runners).

    Prints ``"<desc> 600/3000 (20%) loss=0.02 ... elapsed 4.1 min, ETA 16.5 min"``
    each time another ``every`` fraction of ``total`` is done (and at the end), so
    a log file shows how a long stage advances without tqdm's carriage returns.

    Args:
        total: units of work (steps, episodes, scenes).
        desc: the stage's name.
        initial: units already done (a resumed run).
        every: print at each multiple of this fraction of ``total``.
        enabled: print at all (e.g. ``not progress_bar and is_main_rank``).
    """

    def __init__(
        self, total: int, desc: str, initial: int = 0, every: float = 0.1, enabled: bool = True
    ):
        self.total, self.desc, self.done = max(1, total), desc, initial
        self.start_done, self.enabled = initial, enabled
        self.step = max(1, round(every * self.total))
        self._next = (initial // self.step + 1) * self.step
        self._t0 = time.perf_counter()

    def update(self, n: int = 1, hold: bool = False, **info) -> None:
        """Count ``n`` more units; ``hold``: print nothing yet (no ``info`` to show, e.g. no
        logging window so far), the line that falls due then comes at the next update."""
        self.done += n
        if not self.enabled or hold or (self.done < self._next and self.done < self.total):
            return
        while self._next <= self.done:
            self._next += self.step
        minutes = (time.perf_counter() - self._t0) / 60
        rate = (self.done - self.start_done) / max(minutes, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        extra = "".join(
            f" {k}={v:.4g}" if isinstance(v, float) else f" {k}={v}" for k, v in info.items()
        )
        print(
            f"{self.desc} {self.done}/{self.total} ({100 * self.done / self.total:.0f}%){extra}, "
            f"elapsed {minutes:.1f} min, ETA {eta:.1f} min",
            flush=True,
        )


def _wants_bar(stream) -> bool:
    """A terminal, or a Jupyter cell (whose stream is no TTY but shows tqdm's widget)."""
    if type(stream).__module__.startswith("ipykernel"):
        return True
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def progress_bar(
    iterable=None,
    *,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    initial: int = 0,
    disable: bool = False,
    file=None,
    interval: float = 10.0,
):
    """The progress bar of training and demo collection.

    On a terminal (or in Jupyter) this is ``tqdm.auto.tqdm`` with these arguments; when
    ``file`` (default ``sys.stderr``, where tqdm writes) is not a terminal (a log file,
    ``nohup``, CI) it is a :class:`PlainProgress`: one plain line at most every
    ``interval`` seconds and one at the end, instead of tqdm's carriage-return update
    per step. Either has ``update``, ``set_postfix``, ``close`` and iterates ``iterable``.
    """
    stream = sys.stderr if file is None else file
    if disable or _wants_bar(stream):
        from tqdm.auto import tqdm

        return tqdm(
            iterable, total=total, desc=desc, unit=unit, initial=initial, disable=disable, file=file
        )
    return PlainProgress(iterable, total, desc, unit, initial, stream, interval)


def _clock(seconds: float) -> str:
    """``"4:05"`` or ``"1:02:03"`` (as tqdm writes times)."""
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class PlainProgress:
    """tqdm's interface for a stream that is not a terminal: plain, timed lines.

    Prints ``"train 1200/20000 (6%) 41.3 it/s, elapsed 0:29, ETA 6:46, loss=0.0123"``
    (no carriage return, no ANSI codes) at the first update at least ``interval``
    seconds after the last line, and once more on :meth:`close` if anything advanced
    since. The postfix is the last :meth:`set_postfix`'s.
    """

    def __init__(
        self,
        iterable=None,
        total: int | None = None,
        desc: str = "",
        unit: str = "it",
        initial: int = 0,
        file=None,
        interval: float = 10.0,
    ):
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.n = self.start = self._printed = initial
        self.file, self.interval = file, interval
        self.postfix = ""
        self._t0 = self._last = time.monotonic()
        self._closed = False

    def __iter__(self):
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_postfix(self, **info) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in info.items())

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._print(now)

    def close(self) -> None:
        if not self._closed and self.n != self._printed:
            self._print(time.monotonic())
        self._closed = True

    def _print(self, now: float) -> None:
        elapsed = now - self._t0
        rate = (self.n - self.start) / elapsed if elapsed > 0 else float("nan")
        if not math.isfinite(rate):
            speed = f"? {self.unit}/s"
        elif rate >= 1 or rate == 0:
            speed = f"{rate:.1f} {self.unit}/s"
        else:  # slow units (a demo task: a minute each) read better as seconds per unit
            speed = f"{1 / rate:.1f} s/{self.unit}"
        done, eta = f"{self.n}", ""
        if self.total:
            done = f"{self.n}/{self.total} ({100 * self.n / self.total:.0f}%)"
            if self.n >= self.total:
                left = 0.0
            else:
                left = (self.total - self.n) / rate if rate > 0 else float("nan")
            eta = f", ETA {_clock(left)}"
        head = f"{self.desc} " if self.desc else ""
        tail = f", {self.postfix}" if self.postfix else ""
        line = f"{head}{done} {speed}, elapsed {_clock(elapsed)}{eta}{tail}"
        print(line, file=self.file, flush=True)
        self._last, self._printed = now, self.n
