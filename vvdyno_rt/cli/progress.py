"""Progress of the long commands (sim, demo, verify, report): a bar on stderr when it is a terminal, nothing
otherwise (piped, a log file, systemd) and nothing with --json, so a script's output is what it was."""

from __future__ import annotations

import sys


def enabled(args=None, stream=None) -> bool:
    """Show progress? Only on a terminal (stderr) and never with --json."""
    if args is not None and getattr(args, "json", False):
        return False
    s = stream or sys.stderr
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """``with Progress(total, "demo", on) as p: p.update(done, note)``; a no-op when ``on`` is False."""

    def __init__(self, total: float | None, description: str, on: bool, unit: str = "s") -> None:
        self.total = None if total is None else float(total)  # None: a count without an end known
        self.description = description
        self.on = on
        self.unit = unit
        self._p = None
        self._task = None

    def __enter__(self) -> "Progress":
        if self.on:
            from rich.console import Console
            from rich.progress import BarColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn

            self._p = RichProgress(TextColumn("[bold]{task.description}"), BarColumn(),
                                   TextColumn(("{task.completed:.0f}/{task.total:.0f} " if self.total is not None
                                               else "{task.completed:.0f} ") + self.unit),
                                   TimeElapsedColumn(), TextColumn("{task.fields[note]}"),
                                   console=Console(stderr=True), transient=True)
            self._p.start()
            self._task = self._p.add_task(self.description, total=self.total, note="")
        return self

    def update(self, done: float, note: str = "") -> None:
        if self._p is not None:
            done = float(done) if self.total is None else min(float(done), self.total)
            self._p.update(self._task, completed=done, note=note)

    def __exit__(self, *exc) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None
