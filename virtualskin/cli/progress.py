"""A click progress bar on stderr for long commands, drawn on a terminal only."""

from __future__ import annotations

import sys
from typing import Any

import click


class StderrProgress:
    """A progress bar of ``steps`` steps on stderr, shown from the first report and only on a
    terminal (no progress noise in pipes and CI logs). ``fraction`` reports a share of the
    work done; ``counted`` reports ``(done, total)`` items (the bar then counts items)."""

    def __init__(self, label: str, steps: int = 1000) -> None:
        self.label = label
        self.steps = steps
        self.done = 0
        self.bar: Any = None

    def fraction(self, share: float) -> None:
        """``share`` (0..1) of the work is done."""
        self._advance(min(self.steps, int(share * self.steps)))

    def counted(self, done: int, total: int) -> None:
        """``done`` of ``total`` items are done."""
        if self.bar is None:
            self.steps = max(total, 1)
        self._advance(min(done, total))

    def _advance(self, done: int) -> None:
        if self.bar is None:
            if not sys.stderr.isatty():
                return
            bar: Any = click.progressbar(length=self.steps, label=self.label, file=sys.stderr)
            bar.__enter__()
            self.bar = bar
        step = done - self.done
        if step > 0:
            self.bar.update(step)
            self.done += step

    def close(self) -> None:
        if self.bar is not None:
            self.bar.__exit__(None, None, None)
            self.bar = None
