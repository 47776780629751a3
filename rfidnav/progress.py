"""Progress on long work (reading recordings, ranging a long CSV): a transient bar on stderr
while a terminal watches, nothing otherwise (pipes, CI, tests), so output that scripts read
stays clean."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

Reporter = Callable[[int], None]  # bytes of the recording read so far
REPORT_EVERY = 2000  # messages between reports: a bar update costs more than a message


@contextmanager
def reading(description: str, *paths: str | Path) -> Iterator[Callable[[int, int], None]]:
    """A bar over the total size of ``paths``; yields ``report(file_index, bytes_read_in_it)``."""
    sizes = [Path(p).stat().st_size if Path(p).is_file() else 0 for p in paths]
    with _bar(description, sum(sizes), in_bytes=True) as update:
        yield lambda index, position: update(sum(sizes[:index]) + position)


@contextmanager
def counting(description: str, total: int) -> Iterator[Callable[[int], None]]:
    """A bar over ``total`` items; yields ``report(items_done)``."""
    with _bar(description, total, in_bytes=False) as update:
        yield update


@contextmanager
def fits(description: str) -> Iterator[Callable[[int, int], None]]:
    """A bar whose total is told with the progress: ``report(done, total)`` (work that counts
    its own items, such as calibration's fits, once it has read its input)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    if not console.is_terminal:
        yield lambda done, total: None
        return
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:  # fmt: skip
        task = bar.add_task(description, total=None)
        yield lambda done, total: bar.update(task, completed=done, total=total)


@contextmanager
def _bar(description: str, total: int, in_bytes: bool) -> Iterator[Callable[[int], None]]:
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    if not console.is_terminal or total <= 0:
        yield lambda done: None
        return
    amount = DownloadColumn() if in_bytes else MofNCompleteColumn()
    with Progress(TextColumn("{task.description}"), BarColumn(), amount, TimeRemainingColumn(), console=console,
                  transient=True) as bar:  # fmt: skip
        task = bar.add_task(description, total=total)
        yield lambda done: bar.update(task, completed=done)


def one_file(report: Callable[[int, int], None] | None, index: int = 0) -> Reporter | None:
    """``report`` for the ``index``-th file, as the readers take it."""
    if report is None:
        return None
    return lambda position: report(index, position)


def pool_map(pool, function: Callable, *iterables, description: str) -> list:
    """``list(pool.map(function, *iterables))`` with a bar over the items as they finish (the
    benchmarks' worlds take minutes, and ``map`` says nothing until the last)."""
    from concurrent.futures import as_completed

    futures = [pool.submit(function, *args) for args in zip(*iterables)]
    with counting(description, len(futures)) as report:
        for done, _ in enumerate(as_completed(futures), 1):
            report(done)
    return [future.result() for future in futures]
