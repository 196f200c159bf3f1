"""Progress of a dataset run: a tqdm bar on a terminal, plain periodic log lines otherwise.

Both show targets (or the run's own unit: a retargeting run's clips) done of the total, rows written, rows/s and the success rate so far (targets
with at least one successful row), and an ETA; rates count this run's work only (a resumed run's
earlier shards are in the totals, not in the rate).
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress", "PROGRESS_MODES", "plural"]

PROGRESS_MODES = ("auto", "bar", "log", "none")


def plural(n: int, word: str) -> str:
    """``"1 shard"``, ``"2 shards"``, ``"1,000 targets"``: a count and its noun, for printed text."""
    return f"{n:,} {word}{'' if n == 1 else 's'}"


def _duration(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Reports a run of ``total`` targets of which ``done`` (with ``rows`` rows, ``solved``
    targets solved) were finished before this run.

    Args:
        mode: ``"auto"`` (a bar when ``stream`` is a terminal, else log lines), ``"bar"``,
            ``"log"`` or ``"none"``.
        interval: seconds between log lines (one is always written at the end).
        unit: what ``total`` counts (``"target"``; a retargeting run: ``"clip"``).
        name: the command the lines start with.
    """

    def __init__(
        self,
        total: int,
        done: int = 0,
        rows: int = 0,
        solved: int = 0,
        *,
        mode: str = "auto",
        stream: TextIO | None = None,
        interval: float = 10.0,
        unit: str = "target",
        name: str = "batchik dataset",
    ):
        self.stream = stream or sys.stderr
        self.unit, self.name = unit, name
        if mode == "auto":
            mode = "bar" if getattr(self.stream, "isatty", lambda: False)() else "log"
        self.mode = mode
        self.total, self.done, self.rows, self.solved = total, done, rows, solved
        self._start_done, self._start_rows = done, rows
        self._t0 = self._last_log = time.perf_counter()
        self.interval = interval
        self._bar = None
        if mode == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit=unit, unit_scale=True, file=self.stream,
                             dynamic_ncols=True, desc=name)
            self._bar.set_postfix_str(self._postfix())

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self._t0

    @property
    def rows_per_s(self) -> float:
        """Rows written per second by this run."""
        dt = self.elapsed
        return (self.rows - self._start_rows) / dt if dt > 0 else 0.0

    @property
    def success_rate(self) -> float:
        return self.solved / self.done if self.done else float("nan")

    def _postfix(self) -> str:
        success = f"{100 * self.success_rate:.2f}%" if self.done else "-"  # no target finished yet
        return f"rows {self.rows:,}, {self.rows_per_s:,.0f} rows/s, success {success}"

    def _line(self) -> str:
        new = self.done - self._start_done
        rate = new / self.elapsed if self.elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        pct = 100 * self.done / self.total if self.total else 100.0
        return (f"{self.name}: {self.done:,}/{plural(self.total, self.unit)} ({pct:.1f}%), {self._postfix()}, "
                f"elapsed {_duration(self.elapsed)}, ETA {_duration(eta)}")

    def update(self, targets: int, rows: int, solved: int) -> None:
        """Count one finished piece of ``targets`` targets, ``rows`` rows and ``solved`` solved targets."""
        self.done += targets
        self.rows += rows
        self.solved += solved
        if self._bar is not None:
            self._bar.update(targets)
            self._bar.set_postfix_str(self._postfix(), refresh=False)
        elif self.mode == "log" and time.perf_counter() - self._last_log >= self.interval:
            self._last_log = time.perf_counter()
            print(self._line(), file=self.stream, flush=True)

    def close(self, summary: bool = True) -> None:
        """End the bar; in log mode write the last line unless ``summary`` is False (a run that
        failed: its error is the one line to read)."""
        if self._bar is not None:
            self._bar.close()
        elif self.mode == "log" and summary:
            print(self._line(), file=self.stream, flush=True)
