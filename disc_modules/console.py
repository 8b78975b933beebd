"""What a run prints: plain log lines in files, no noise the library itself causes.

TorchRL's console handler colours every line with ANSI escapes, which land
verbatim in log files (``nohup ... > run.log``); :func:`plain_logs` swaps its
formatter for a plain one when the stream is not a terminal. Noise from
dependencies that the library triggers is silenced where it is triggered
(:data:`BCLOSS_ANNOTATION_WARNING`, the text encoder's weight-loading bar), never
with a blanket filter.
"""

from __future__ import annotations

import logging
import sys
import time

__all__ = ["plain_logs", "BCLOSS_ANNOTATION_WARNING", "StageLines"]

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

    def update(self, n: int = 1, **info) -> None:
        self.done += n
        if not self.enabled or (self.done < self._next and self.done < self.total):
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
