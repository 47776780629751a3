"""Zenoh shell of the reader_gateway service: `rfidnav run reader_gateway --profile ...`."""
from __future__ import annotations

import sys

from services.common.generic_main import main as _run


def main(argv: list[str] | None = None) -> int:
    return _run("reader_gateway", argv)


if __name__ == "__main__":
    sys.exit(main())
