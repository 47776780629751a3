"""Argument handling shared by every service entry point (``rfidnav run <service> ...``)."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from rfidnav.services.common.config import LoadedProfile
from rfidnav.services.registry import load_profile
from rfidnav.services.shell.bus import ZenohSettings
from rfidnav.services.shell.service import ServiceContext


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="sim", help="profile name (deploy/profiles) or path")
    parser.add_argument("--site", help="site file (overrides the profile's)")
    parser.add_argument("--scenario", help="scenario file (sim; overrides the profile's)")
    parser.add_argument("--instance", help="instance name (default: the host's)")
    parser.add_argument("--vehicle", help="serve only this vehicle (vehicle hosts)")
    parser.add_argument("--rsu", help="serve only this RSU of the site (one RSU's service set)")
    parser.add_argument("--role", choices=["rsu", "vehicle"], help="serve only this role of the host")
    parser.add_argument("--mode", choices=["client", "peer", "router"], help="zenoh mode")
    parser.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to")
    parser.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on")
    parser.add_argument("--zenoh-config", help="zenoh JSON5 config file")
    parser.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--log-level", default=os.environ.get("RFIDNAV_LOG", "INFO"))


def zenoh_settings(args: argparse.Namespace, profile: LoadedProfile) -> ZenohSettings:
    z = profile.profile.zenoh
    config = args.zenoh_config or (str(profile.resolve(z.config)) if z.config else None)
    return ZenohSettings(
        mode=args.mode or z.mode,
        connect=args.connect or list(z.connect),
        listen=args.listen or list(z.listen),
        config_file=config,
    )


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s[%(process)d] %(message)s"
    )


def context_from_args(name: str, args: argparse.Namespace) -> tuple[ServiceContext, LoadedProfile]:
    setup_logging(args.log_level)
    profile = load_profile(args.profile, site_override=args.site, scenario_override=args.scenario)
    try:
        profile = profile.serving(getattr(args, "rsu", None), getattr(args, "role", None))
    except ValueError as exc:
        raise SystemExit(f"rfidnav run {name}: {exc}") from None
    instance = (
        args.instance
        or args.vehicle
        or profile.profile.vehicle_id
        or profile.profile.rsu_id
        or os.uname().nodename.split(".")[0].replace(" ", "_")
        or "local"
    )
    ctx = ServiceContext(
        name=name,
        instance=instance,
        site_id=profile.site.site_id,
        zenoh=zenoh_settings(args, profile),
        parent_pid=args.parent_pid,
    )
    ctx.install_signal_handlers()
    return ctx, profile
