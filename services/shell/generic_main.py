"""Entry point for the message-driven services: the registry says what each one consumes."""

from __future__ import annotations

import argparse

from rfidnav.services.registry import SERVICES, build_core, input_selectors, on_demand
from rfidnav.services.shell.cli import add_service_arguments, context_from_args
from rfidnav.services.shell.service import run_message_service


def main(name: str, argv: list[str] | None = None) -> int:
    entry = SERVICES[name]
    parser = argparse.ArgumentParser(prog=f"rfidnav run {name}", description=entry.description)
    add_service_arguments(parser)
    args = parser.parse_args(argv)
    ctx, profile = context_from_args(name, args)
    core = build_core(name, profile, args.vehicle)
    run_message_service(
        ctx, core, entry.inputs, selectors=input_selectors(name, profile), on_demand=on_demand(name, profile)
    )
    return 0
