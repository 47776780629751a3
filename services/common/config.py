"""Host profiles (sim, rsu, vehicle): which services run, how zenoh connects, which site."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from importlib.resources import files
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from rfidnav.schemas.site import Site, load_site

# The shipped deployment files are package data of ``rfidnav.deploy`` (``deploy/`` in a checkout,
# ``site-packages/rfidnav/deploy`` in a wheel): found the same way wherever rfidnav is installed.
DEPLOY_DIR = Path(str(files("rfidnav.deploy")))
PROFILE_DIR = DEPLOY_DIR / "profiles"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class ZenohProfile(_Strict):
    mode: str = Field("client", pattern="^(client|peer|router)$")
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)
    config: str | None = Field(None, description="zenoh JSON5 config file, relative to the profile")


class FleetVehicle(_Strict):
    vehicle_id: str
    epc: str


class Profile(_Strict):
    profile: str
    description: str = ""
    site: str
    scenario: str | None = None
    zenoh: ZenohProfile = ZenohProfile()
    router_listen: list[str] = Field(default_factory=list, description="endpoints the launcher's router listens on")
    router_connect: list[str] = Field(default_factory=list, description="other hosts' routers to connect to")
    services: list[str]
    vehicle_id: str | None = Field(None, description="this host's vehicle (vehicle profile)")
    rsu_id: str | None = Field(None, description="this host's RSU (rsu profile)")
    fleet: list[FleetVehicle] = Field(default_factory=list, description="enrolled vehicles and their tag EPCs")
    fleet_keys: str | None = Field(
        None, description="TOML file of per-vehicle velocity keys, relative to the profile (or RFIDNAV_FLEET_KEYS)"
    )
    runs_dir: str = Field(
        "runs", description="where recordings go; a relative path is taken from the current directory"
    )
    options: dict[str, dict[str, Any]] = Field(default_factory=dict, description="per-service options")
    rsu_service_sets: bool = Field(
        False,
        description="start the reader gateway, ranging and fusion once per RSU of the site (each its own "
        "processes, as on one host per RSU) instead of once for the whole host",
    )


@dataclass
class LoadedProfile:
    profile: Profile
    path: Path
    site: Site
    site_path: Path
    scenario_path: Path | None
    extra: dict[str, Any] = field(default_factory=dict)
    # one process of an RSU service set (`rfidnav run ... --rsu ID`) serves that role only
    role: str | None = None

    def resolve(self, relative: str) -> Path:
        return (self.path.parent / relative).resolve()

    def runs_path(self) -> Path:
        """Relative to the working directory, not the profile: a profile shipped inside the installed
        package must not send recordings into site-packages."""
        return Path(self.profile.runs_dir).expanduser().resolve()

    def options(self, service: str) -> dict[str, Any]:
        return dict(self.profile.options.get(service, {}))

    def with_options(self, service: str, **values: Any) -> LoadedProfile:
        """This profile with ``values`` set in ``[options.<service>]`` (for a comparison run)."""
        options = {**self.profile.options, service: {**self.options(service), **values}}
        return replace(self, profile=self.profile.model_copy(update={"options": options}))

    def serving(self, rsu_id: str | None = None, role: str | None = None) -> LoadedProfile:
        """This profile narrowed to one RSU of the site (its service set) or one role of the host."""
        if rsu_id is not None:
            if rsu_id not in {r.rsu_id for r in self.site.rsus}:
                known = ", ".join(r.rsu_id for r in self.site.rsus)
                raise ValueError(f"site {self.site.site_id!r} has no RSU {rsu_id!r}; known: {known}")
            return replace(self, profile=self.profile.model_copy(update={"rsu_id": rsu_id}), role="rsu")
        return replace(self, role=role) if role is not None else self

    def fleet(self) -> dict[str, str]:
        """vehicle id -> EPC: from the profile, and in the sim from the scenario's vehicles."""
        fleet = {v.vehicle_id: v.epc for v in self.profile.fleet}
        if self.scenario_path is not None:
            from rfidnav.schemas.scenario import load_scenario

            scenario, _ = load_scenario(self.scenario_path)
            fleet.update({v.vehicle_id: v.epc for v in scenario.vehicles})
        return fleet


def find_profile(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.exists():
        return path.resolve()
    candidate = PROFILE_DIR / f"{name_or_path}.toml"
    if candidate.exists():
        return candidate
    known = sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))
    raise FileNotFoundError(f"no profile {name_or_path!r}; known profiles: {', '.join(known)}")


def load_profile(
    name_or_path: str, site_override: str | None = None, scenario_override: str | None = None
) -> LoadedProfile:
    path = find_profile(name_or_path)
    with open(path, "rb") as f:
        profile = Profile.model_validate(tomllib.load(f))
    scenario_path = None
    if scenario_override:
        scenario_path = Path(scenario_override).resolve()
    elif profile.scenario:
        scenario_path = (path.parent / profile.scenario).resolve()
    if site_override:
        site_path = Path(site_override).resolve()
    elif scenario_path is not None and not profile.site:
        from rfidnav.schemas.scenario import load_scenario

        site_path = load_scenario(scenario_path)[1]
    else:
        site_path = (path.parent / profile.site).resolve()
    return LoadedProfile(profile, path, load_site(site_path), site_path, scenario_path)
