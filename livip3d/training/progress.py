"""A dependency-free text progress bar (no tqdm): step, loss, it/s and ETA on one line."""
from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["ProgressBar", "format_duration"]


def format_duration(seconds: float) -> str:
    """Seconds as ``H:MM:SS`` (or ``M:SS`` under an hour); ``?`` when unknown."""
    if seconds != seconds or seconds == float("inf") or seconds < 0:
        return "?"
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class ProgressBar:
    """Progress of steps ``start .. total`` on `stream` (default stderr).

    On a terminal the line is redrawn in place (carriage return); otherwise (a log file, a pipe)
    one line is printed every `every` steps and at the last step. The rate (it/s) and the ETA
    are from the steps run by this bar (a resumed run does not count the earlier ones).

    Args:
        total: the last step number. start: the step the bar starts from (0, or a resumed step).
        width: characters of the bar. every: steps between lines when not on a terminal.
        enabled: False draws nothing (the non-zero ranks of a distributed run).
    """

    def __init__(self, total: int, start: int = 0, stream: TextIO | None = None, width: int = 24,
                 every: int = 1, enabled: bool = True) -> None:
        self.total, self.start, self.width, self.every, self.enabled = total, start, width, max(every, 1), enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.began = time.perf_counter()
        self.last_len = 0

    def line(self, step: int, **values: float) -> str:
        """The text shown after `step` steps, with `values` (e.g. ``loss=1.23``) after the bar."""
        done = max(step - self.start, 0)
        elapsed = time.perf_counter() - self.began
        rate = done / elapsed if elapsed > 0 and done else float("nan")
        eta = (self.total - step) / rate if rate == rate and rate > 0 else float("nan")
        frac = step / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        extra = " ".join(f"{k} {v:.4g}" for k, v in values.items())
        rate_text = f"{rate:.2f} it/s" if rate == rate else "? it/s"
        return (f"step {step}/{self.total} [{bar}] {100 * frac:3.0f}% {extra} | {rate_text} | "
                f"elapsed {format_duration(elapsed)} | ETA {format_duration(eta)}")

    def update(self, step: int, **values: float) -> None:
        """Shows the state after `step` steps."""
        if not self.enabled:
            return
        text = self.line(step, **values)
        if self.tty:
            pad = " " * max(self.last_len - len(text), 0)
            self.stream.write("\r" + text + pad)
            self.last_len = len(text)
        elif (step - self.start) % self.every == 0 or step == self.total:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Ends the in-place line (on a terminal)."""
        if self.enabled and self.tty and self.last_len:
            self.stream.write("\n")
            self.stream.flush()
