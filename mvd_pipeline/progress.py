"""Progress bars for long work (rich): episodes, frames/s and mean return."""

from __future__ import annotations

import math
import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

# Progress and messages go to stderr, so stdout stays for results a script may parse.
console = Console(stderr=True)


class EpisodeProgress:
    """A bar over episodes with frames/s and the mean return of the episodes so far."""

    def __init__(self, description: str, total: int, enabled: bool = True):
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("episodes"),
            TextColumn("{task.fields[fps]:>7.1f} frames/s"),
            TextColumn("return {task.fields[mean_return]}"),
            TimeElapsedColumn(),
            console=console,
            disable=not enabled,
            transient=False,
        )
        self._task = self._progress.add_task(description, total=total, fps=0.0, mean_return="-")
        self._start = time.perf_counter()
        self._started = False

    def start(self) -> None:
        """Show the bar: called once the inputs are checked, so an error prints alone."""
        if not self._started:
            self._started = True
            self._start = time.perf_counter()
            self._progress.start()

    def update(self, episodes: int, frames: int, returns: list[float]) -> None:
        elapsed = max(time.perf_counter() - self._start, 1e-9)
        mean = sum(returns) / len(returns) if returns else math.nan
        self._progress.update(self._task, completed=episodes, fps=frames / elapsed, mean_return=f"{mean:.1f}")

    def __enter__(self) -> EpisodeProgress:
        return self

    def __exit__(self, *exc) -> None:
        self._progress.stop()


class StepProgress:
    """A bar over training steps with the latest losses and updates/s."""

    def __init__(self, description: str, total: int, start: int = 0, enabled: bool = True, unit: str = "step"):
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn(unit + "s"),
            TextColumn("{task.fields[rate]:>6.2f} upd/s"),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=console,
            disable=not enabled,
        )
        self._task = self._progress.add_task(description, total=total, completed=start, rate=0.0, info="")
        self._start_step = start
        self._start = time.perf_counter()

    def update(self, step: int, info: dict[str, float] | None = None, updates: int | None = None) -> None:
        elapsed = max(time.perf_counter() - self._start, 1e-9)
        done = (step - self._start_step) if updates is None else updates
        text = "  ".join(f"{k} {v:.3g}" for k, v in (info or {}).items())
        self._progress.update(self._task, completed=step, rate=done / elapsed, info=text)

    def __enter__(self) -> StepProgress:
        self._progress.start()
        return self

    def __exit__(self, *exc) -> None:
        self._progress.stop()
