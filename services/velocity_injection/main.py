"""Zenoh shell of the velocity_injection service: `rfidnav run velocity_injection --profile ...`."""

from __future__ import annotations

import sys

from rfidnav.services.shell.generic_main import main as _run


def main(argv: list[str] | None = None) -> int:
    return _run("velocity_injection", argv)


if __name__ == "__main__":
    sys.exit(main())
