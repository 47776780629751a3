"""Zenoh shell of the fusion service: `rfidnav run fusion --profile ...`."""

from __future__ import annotations

import sys

from rfidnav.services.shell.generic_main import main as _run


def main(argv: list[str] | None = None) -> int:
    return _run("fusion", argv)


if __name__ == "__main__":
    sys.exit(main())
