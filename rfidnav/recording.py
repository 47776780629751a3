"""Reading a recording: every message of an MCAP file through mcap's own reader, with a file that
is not one (or is cut short) reported as such, in one line, rather than as the reader's internals."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from rfidnav.progress import REPORT_EVERY

MCAP_MAGIC = b"\x89MCAP0\r\n"  # every MCAP file's first eight bytes (the MCAP specification)


class RecordingError(ValueError):
    """A file that is not a readable MCAP recording."""


def mcap_messages(path: str | Path, progress: Callable[[int], None] | None = None) -> Iterator[tuple[Any, Any]]:
    """(channel, message) of every message in log-time order; ``progress`` is told the bytes read
    so far now and then (``rfidnav.progress``)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP recording (it does not begin with MCAP's magic bytes)")
        f.seek(0)
        try:
            messages = make_reader(f).iter_messages(log_time_order=True)
        except Exception as exc:  # noqa: BLE001 - whatever a damaged file makes mcap's reader raise
            raise _unreadable(path, exc) from exc
        count = 0
        while True:
            try:
                _schema, channel, message = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001 - a cut file fails anywhere: short seeks, bad UTF-8, ...
                raise _unreadable(path, exc) from exc
            if progress is not None and count % REPORT_EVERY == 0:
                progress(f.tell())
            count += 1
            yield channel, message


def _unreadable(path: str | Path, exc: Exception) -> RecordingError:
    return RecordingError(
        f"{path}: not a readable MCAP recording ({str(exc) or type(exc).__name__}); if it was cut short, "
        "`rfidnav recover` keeps its intact messages"
    )
