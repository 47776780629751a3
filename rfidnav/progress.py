"""Progress on long reads of recordings: a transient bar on stderr while a terminal watches,
nothing otherwise (pipes, CI, tests), so output that scripts read stays clean."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

Reporter = Callable[[int], None]  # bytes of the recording read so far
REPORT_EVERY = 2000  # messages between reports: a bar update costs more than a message


@contextmanager
def reading(description: str, *paths: str | Path) -> Iterator[Callable[[int, int], None]]:
    """A bar over the total size of ``paths``; yields ``report(file_index, bytes_read_in_it)``."""
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    sizes = [Path(p).stat().st_size if Path(p).is_file() else 0 for p in paths]
    if not console.is_terminal or not sum(sizes):
        yield lambda index, position: None
        return
    columns = (TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task(description, total=sum(sizes))
        yield lambda index, position: bar.update(task, completed=sum(sizes[:index]) + position)


def one_file(report: Callable[[int, int], None] | None, index: int = 0) -> Reporter | None:
    """``report`` for the ``index``-th file, as the readers take it."""
    if report is None:
        return None
    return lambda position: report(index, position)
