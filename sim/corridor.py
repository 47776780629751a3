"""The corridor study's site and scenario: eight RSUs along the demo road and a hundred tagged
vehicles at 12-30 m/s, the load at which one ranging and one fusion for the whole site fell
seconds behind (and which one service set per RSU is for: ``deploy/profiles/corridor.toml``).

    python -m rfidnav.sim.corridor [--rsus 8] [--vehicles 100] [--seed 15]

writes ``deploy/sites/corridor.toml`` and ``sim/scenarios/corridor.toml`` (both are committed;
this is how they were made). The RSUs stand every 250 m from s = 300 m, each with one antenna
5.5 m beside the road facing oncoming traffic as the demo's do; the vehicles enter spread over
the first 1.5 km in both lanes, each with its own speed (drawn uniformly, drifting by up to 2 m/s)
and about one in five changing lane once.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rfidnav.services.common.config import DEPLOY_DIR

SIM_DIR = Path(__file__).resolve().parent
DEMO_SITE = DEPLOY_DIR / "sites" / "demo.toml"


def corridor_site(rsus: int = 8, spacing_m: float = 250.0, first_s_m: float = 300.0) -> str:
    """The demo site's road, road tags and bumper reader, with ``rsus`` RSUs along the road."""
    demo = DEMO_SITE.read_text()
    head, rest = demo.split("[[rsus]]", 1)
    tail = rest[rest.index("[[road_tags]]") :]
    head = head.replace('site_id = "demo"', 'site_id = "corridor"').replace(
        'description = "two-lane carriageway, two RSUs, RFID-ANS tags in both lane centres"',
        f'description = "the demo carriageway with {rsus} RSUs every {spacing_m:.0f} m (the corridor study)"',
    )
    head = head.replace(
        "# Demo site: a 2 km two-lane carriageway with two roadside units and RFID-ANS road tags.",
        f"# Corridor site: the demo carriageway with {rsus} roadside units every {spacing_m:.0f} m.\n"
        "# Written by `python -m rfidnav.sim.corridor`; edit that, not this.",
    )
    blocks = []
    for i in range(rsus):
        antenna = (
            f"antenna_id = 1, s_m = {first_s_m + i * spacing_m:.1f}, lateral_m = -5.5, height_m = 1.2, "
            "yaw_deg = 180.0, beamwidth_deg = 63.0, phase_offset_calibrated = true"
        )
        reader = f'{{ host = "127.0.0.1", port = {5084 + i}, user_memory_words = 8 }}'
        lines = ["[[rsus]]", f'rsu_id = "rsu{i + 1}"', "road_id = 101", f"reader = {reader}"]
        blocks.append("\n".join([*lines, "antennas = [", f"  {{ {antenna} }},", "]", ""]))
    return head + "\n".join(blocks) + "\n" + tail


def corridor_scenario(vehicles: int = 100, seed: int = 15, duration_s: float = 90.0) -> str:
    rng = np.random.default_rng(seed)
    lines = [
        f"# Corridor scenario: {vehicles} tagged vehicles at 12-30 m/s past the corridor site's RSUs.",
        "# Written by `python -m rfidnav.sim.corridor`; edit that, not this.",
        'name = "corridor"',
        'site = "../../deploy/sites/corridor.toml"',
        f"seed = {seed}",
        f"duration_s = {duration_s:.1f}",
        "step_s = 0.005",
        "",
        "[rf]",
        "read_rate_hz = 30.0",
        "phase_noise_rad = 0.1",
        "pi_flip_probability = 0.5",
        "",
    ]
    for i in range(vehicles):
        speed = float(rng.uniform(12.0, 30.0))
        knots = [(t, float(np.clip(speed + rng.uniform(-2.0, 2.0), 10.0, 32.0))) for t in (0.0, duration_s / 2)]
        knots.append((duration_s, float(np.clip(knots[-1][1] + rng.uniform(-2.0, 2.0), 10.0, 32.0))))
        lane = int(rng.integers(0, 2))
        profile = ", ".join(f"[{t:.0f}, {v:.2f}]" for t, v in knots)
        lines += [
            "[[vehicles]]",
            f'vehicle_id = "veh{i + 1}"',
            f'epc = "300833b2ddd90140{i + 1:08x}"',
            "road_id = 101",
            f"lane = {lane}",
            f"start_s_m = {float(rng.uniform(0.0, 1500.0)):.1f}",
            f"speed_profile = [{profile}]",
        ]
        if rng.uniform() < 0.2:
            when = float(rng.uniform(5.0, duration_s - 10.0))
            lines.append(f"lane_changes = [{{ time_s = {when:.1f}, to_lane = {1 - lane} }}]")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rsus", type=int, default=8)
    parser.add_argument("--vehicles", type=int, default=100)
    parser.add_argument("--seed", type=int, default=15)
    args = parser.parse_args()
    (DEPLOY_DIR / "sites" / "corridor.toml").write_text(corridor_site(args.rsus))
    (SIM_DIR / "scenarios" / "corridor.toml").write_text(corridor_scenario(args.vehicles, args.seed))


if __name__ == "__main__":
    main()
