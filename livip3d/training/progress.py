"""The training progress bar, drawn by tqdm: step, percentage, bar, ETA, it/s, then the loss.

The ETA comes before the loss and the learning rate, so that a narrow terminal (tqdm sizes the
bar to the terminal width and cuts what does not fit at the right) still shows it.
"""
from __future__ import annotations

import sys
import time
from typing import TextIO

from tqdm import tqdm

__all__ = ["ProgressBar", "format_duration"]

# n_fmt / total_fmt: the step; remaining: tqdm's ETA; rate_noinv_fmt: always "x it/s".
_BAR_FORMAT = "step {n_fmt}/{total_fmt} {percentage:3.0f}%|{bar}| ETA {remaining} {rate_noinv_fmt}{postfix}"


def format_duration(seconds: float) -> str:
    """Seconds as ``H:MM:SS`` (or ``M:SS`` under an hour); ``?`` when unknown."""
    if seconds != seconds or seconds == float("inf") or seconds < 0:
        return "?"
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def _postfix(values: dict) -> str:
    return "".join(f" {k} {v:.4g}" for k, v in values.items())


class ProgressBar:
    """Progress of steps ``start .. total`` on `stream` (default stderr).

    On a terminal, a tqdm bar redrawn in place, as wide as the terminal (80 columns fit
    ``step 1200/2400  50%|#####     | ETA 04:31 4.42it/s loss 1.234 lr 0.0009``); otherwise (a
    log file, a pipe) one such line (tqdm's formatting, a 10-character bar) every `every` steps
    and at the last step. The rate (it/s) and the ETA are from the steps run by this bar (a
    resumed run does not count the earlier ones).

    Args:
        total: the last step number. start: the step the bar starts from (0, or a resumed step).
        stream: where to draw (default stderr). every: steps between lines when not on a terminal.
        enabled: False draws nothing (the non-zero ranks of a distributed run).
    """

    def __init__(self, total: int, start: int = 0, stream: TextIO | None = None, every: int = 1,
                 enabled: bool = True) -> None:
        self.total, self.start, self.every, self.enabled = total, start, max(every, 1), enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.began = time.perf_counter()
        self._bar = None
        if enabled and self.tty:
            self._bar = tqdm(total=total, initial=start, file=self.stream, dynamic_ncols=True, ascii=False,
                             bar_format=_BAR_FORMAT, smoothing=0.1, mininterval=0.2, leave=True)

    def line(self, step: int, **values: float) -> str:
        """The text shown after `step` steps, with `values` (e.g. ``loss=1.23``) after the ETA."""
        return tqdm.format_meter(step, self.total, time.perf_counter() - self.began, bar_format=_BAR_FORMAT,
                                 postfix=_postfix(values).lstrip(), initial=self.start, ascii=True)

    def update(self, step: int, **values: float) -> None:
        """Shows the state after `step` steps."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.set_postfix_str(_postfix(values).lstrip(), refresh=False)
            self._bar.update(step - self._bar.n)
            if step >= self.total:
                self._bar.refresh()
        elif (step - self.start) % self.every == 0 or step == self.total:
            self.stream.write(self.line(step, **values) + "\n")
            self.stream.flush()

    def close(self) -> None:
        """Ends the bar (on a terminal: leaves its last state on screen)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
