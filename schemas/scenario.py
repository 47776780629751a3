"""Scenario files: the vehicles, their speed profiles and lane changes, and the hidden truths of
the simulated hardware (RF impairments, odometry errors). Validated like every config file."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from rfidnav.schemas.messages import EPC_PATTERN


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class RfParams(_Strict):
    """The simulated reader/tag link's hidden truths (``sim.rf`` applies them)."""

    dwell_s: float = Field(0.2, gt=0, le=0.4)
    read_rate_hz: float = Field(30.0, gt=0)
    rssi_at_1m_dbm: float = -16.0
    sensitivity_dbm: float = -84.0
    rate_falloff_db: float = Field(6.0, gt=0, description="read rate ramps up over this margin")
    shadowing_db: float = Field(1.5, ge=0)
    phase_noise_rad: float = Field(0.1, ge=0, description="at good signal")
    good_signal_dbm: float = -65.0
    max_phase_noise_rad: float = 1.0
    pi_flip_probability: float = Field(0.5, ge=0, le=1)
    offset_slope_rad_per_hz: float = Field(0.0, description="hardware slope m of phi_o(f) (cable/group delay)")
    channel_jitter_rad: float = Field(0.0, ge=0, description="per-channel offset jitter (1-sigma)")
    doppler_noise_hz: float = Field(2.0, ge=0)
    two_ray_reflection: float = Field(0.0, ge=-1, le=1, description="ground reflection coefficient (0: free space)")
    ground_permittivity: float | None = Field(
        None,
        gt=1,
        description="instead of the constant: a Fresnel ground of this relative permittivity "
        "(asphalt and dry soil ~3-6, wet soil ~15-25), its reflection depending on the grazing angle",
    )
    ground_conductivity_s_per_m: float = Field(0.0, ge=0, description="the Fresnel ground's conductivity")
    ground_roughness_m: float = Field(0.0, ge=0, description="rms surface height (Rayleigh roughness factor)")
    ground_polarization: Literal["horizontal", "vertical", "circular"] = "horizontal"
    report_doppler: bool = Field(True, description="whether the reader reports Doppler (an Impinj extension)")
    quantize: bool = True


class LaneChange(_Strict):
    time_s: float = Field(ge=0)
    to_lane: int
    duration_s: float = Field(4.0, gt=0)


class SimVehicle(_Strict):
    vehicle_id: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    epc: str = Field(pattern=EPC_PATTERN)
    road_id: int
    lane: int
    start_s_m: float
    tag_height_m: float = Field(1.2, gt=0)
    speed_profile: list[tuple[float, float]] = Field(min_length=1, description="(time s, speed m/s) knots")
    lane_changes: list[LaneChange] = Field(default_factory=list)
    tag_seen_from_behind: bool = Field(
        False,
        description="a roof or plate tag an antenna also reads once the vehicle has passed it "
        "(default: a windscreen tag, which faces forward)",
    )

    @model_validator(mode="after")
    def _profile_is_sane(self) -> SimVehicle:
        times = [t for t, _ in self.speed_profile]
        if times != sorted(times) or any(v < 0 for _, v in self.speed_profile):
            raise ValueError(f"{self.vehicle_id}: speed profile needs increasing times and speeds >= 0")
        return self


class OdometryParams(_Strict):
    rate_hz: float = Field(20.0, gt=0)
    scale_error: float = Field(0.01, description="1-sigma of each vehicle's speedometer scale error")
    noise_mps: float = Field(0.1, ge=0)
    latency_s: float = Field(0.05, ge=0)


class Scenario(_Strict):
    name: str
    site: str = Field(description="site file, relative to the scenario file")
    seed: int = 0
    duration_s: float = Field(gt=0)
    step_s: float = Field(0.005, gt=0, le=0.05)
    report_interval_s: float = Field(0.02, gt=0, description="reader report batching")
    truth_rate_hz: float = Field(10.0, gt=0)
    road_tag_deployment_error: bool = True
    rf: RfParams = RfParams()
    odometry: OdometryParams = OdometryParams()
    vehicles: list[SimVehicle] = Field(min_length=1)


def load_scenario(path: str | Path) -> tuple[Scenario, Path]:
    """The scenario and the resolved path of its site file."""
    path = Path(path)
    with open(path, "rb") as f:
        scenario = Scenario.model_validate(tomllib.load(f))
    return scenario, (path.parent / scenario.site).resolve()
