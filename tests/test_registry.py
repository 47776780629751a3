"""The one registry: every CLI command, the launcher's start order and replay derive from it, and
a profile that names an unknown service or option is refused with a message that says where."""

from __future__ import annotations

import importlib

import pytest

from rfidnav.cli import build_parser
from rfidnav.schemas.topics import TOPICS_BY_NAME
from rfidnav.services.registry import SERVICES, START_ORDER, ProfileError, load_profile
from tests.conftest import REPO


def _edited_sim_profile(tmp_path, old: str = "", new: str = "") -> str:
    """The shipped sim profile with its relative paths made absolute and one edit."""
    text = (REPO / "deploy/profiles/sim.toml").read_text()
    text = text.replace('"../sites/demo.toml"', f'"{REPO}/deploy/sites/demo.toml"')
    text = text.replace('"../../sim/scenarios/default.toml"', f'"{REPO}/sim/scenarios/default.toml"')
    assert old in text
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(old, new) if old else text)
    return str(path)


def test_every_entry_names_a_module_with_main_and_table_topics():
    for entry in SERVICES.values():
        assert callable(importlib.import_module(entry.module).main), entry.name
        for name in entry.inputs + entry.outputs:
            assert name in TOPICS_BY_NAME, (entry.name, name)
    assert START_ORDER[0] == "recorder" and START_ORDER[-1] == "sim"


def test_cli_choices_come_from_the_registry():
    parser = build_parser()
    run = parser.parse_args(["run", "fusion"])
    assert run.service == "fusion"
    with pytest.raises(SystemExit):
        parser.parse_args(["replay", "x.mcap", "--service", "reader_gateway"])  # its input is not logged
    assert parser.parse_args(["replay", "x.mcap", "--service", "ranging"]).service == "ranging"


def test_unknown_service_option_or_value_is_an_error(tmp_path):
    assert load_profile(_edited_sim_profile(tmp_path)).profile.profile == "sim"
    cases = [
        ('method = "multifreq"', 'methd = "thesis"', r"\[options.ranging\] methd: Extra inputs"),
        ('method = "multifreq"', 'method = "guess"', r"\[options.ranging\] method: Input should be"),
        ("[options.sim]", "[options.simm]", r"\[options.simm\] names no service"),
        ("speed = 2.0", "speed = -1", r"\[options.sim\] speed: Input should be greater"),
        ('"lane_positioning", "sim"]', '"lane_positioning", "simm"]', r"unknown service\(s\) simm"),
    ]
    for old, new, message in cases:
        with pytest.raises(ProfileError, match=message):
            load_profile(_edited_sim_profile(tmp_path, old, new))


def test_the_systemd_unit_runs_unprivileged_and_its_command_line_parses():
    import configparser
    import shlex

    from rfidnav.cli import build_parser
    from tests.conftest import REPO

    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.read(REPO / "deploy" / "systemd" / "rfidnav@.service")
    service = unit["Service"]
    assert service["User"] not in ("", "root") and service["Restart"] == "always"
    assert service["NoNewPrivileges"] == "yes"
    argv = shlex.split(service["ExecStart"].replace("%i", "rsu"))
    args = build_parser().parse_args(argv[1:])
    assert args.profile == "rsu" and args.secure and args.certs
