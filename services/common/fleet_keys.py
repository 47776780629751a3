"""Per-vehicle keys that authenticate velocity (tag-memory records and V2X reports).

A keys file is TOML, kept outside the repository and readable only by the service user::

    [keys]
    veh1 = "<64 hex digits>"                      # key id 0
    veh2 = { 0 = "<hex>", 1 = "<hex>" }           # several ids while a key is rotated

The vehicle signs with its highest key id; the RSU accepts any id it holds. ``rfidnav keys new``
writes such a file with fresh random keys (mode 0600). Where services find it: the environment
variable ``RFIDNAV_FLEET_KEYS`` (the launcher sets it for its children), else the profile's
``fleet_keys``. Keys never appear in logs, health or recordings.
"""

from __future__ import annotations

import os
import secrets
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ENV_VAR = "RFIDNAV_FLEET_KEYS"
KEY_BYTES = 32


class FleetKeyError(ValueError):
    pass


@dataclass(frozen=True)
class FleetKeys:
    keys: dict[str, dict[int, bytes]] = field(default_factory=dict)  # vehicle id -> key id -> key

    def signing_key(self, vehicle_id: str) -> tuple[int, bytes] | None:
        ids = self.keys.get(vehicle_id)
        if not ids:
            return None
        key_id = max(ids)
        return key_id, ids[key_id]

    def key(self, vehicle_id: str, key_id: int) -> bytes | None:
        return self.keys.get(vehicle_id, {}).get(key_id)


def load_fleet_keys(path: Path) -> FleetKeys:
    try:
        mode = path.stat().st_mode
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise FleetKeyError(f"{path}: cannot read fleet keys ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise FleetKeyError(f"{path}: not valid TOML ({exc})") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise FleetKeyError(f"{path}: fleet keys must be readable by their owner only (chmod 600)")
    keys: dict[str, dict[int, bytes]] = {}
    for vehicle, value in (data.get("keys") or {}).items():
        entries = value if isinstance(value, dict) else {"0": value}
        keys[vehicle] = {}
        for key_id, text in entries.items():
            try:
                number, key = int(key_id), bytes.fromhex(str(text))
            except ValueError:
                raise FleetKeyError(f"{path}: key {vehicle}/{key_id} is not an id and hex digits") from None
            if not 0 <= number <= 15 or len(key) < 16:
                raise FleetKeyError(f"{path}: key {vehicle}/{key_id}: ids are 0-15 and keys at least 16 bytes")
            keys[vehicle][number] = key
    return FleetKeys(keys)


def find_fleet_keys(profile_setting: Path | None) -> FleetKeys | None:
    """The fleet keys this service should use, or None when none are provisioned."""
    env = os.environ.get(ENV_VAR)
    path = Path(env) if env else profile_setting
    return load_fleet_keys(path) if path is not None else None


def simulator_keys(vehicles: list[str]) -> FleetKeys:
    """Keys for an in-process simulation only: derived from the vehicle ids, so not secret."""
    import hashlib

    return FleetKeys({v: {0: hashlib.sha256(b"rfidnav-simulator-only:" + v.encode()).digest()} for v in vehicles})


def write_new_keys(path: Path, vehicles: list[str]) -> None:
    """A keys file with a fresh random key per vehicle, created readable by its owner only."""
    lines = ["# rfidnav fleet keys: secret, never commit or share", "[keys]"]
    lines += [f'{vehicle} = "{secrets.token_hex(KEY_BYTES)}"' for vehicle in vehicles]
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines) + "\n")
    os.chmod(path, 0o600)
