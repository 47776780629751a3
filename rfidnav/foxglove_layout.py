"""A Foxglove layout for a site's recordings: the map with every fused vehicle, the 3D scene of
the road, antennas and vehicles, and plots of the tracks' along-road position and the ranges.

``deploy/foxglove/demo-layout.json`` is this layout for the sim profile's demo site (import it in
Foxglove: Layouts, Import from file, then open a recording of ``make demo``); ``python -m
rfidnav.foxglove_layout --profile PROFILE`` writes one for another profile's site and vehicles.
Plots need exact topics, and a track's topic names its RSU and EPC, so the layout lists the
fleet's EPCs under every RSU (the sim profile's one fusion publishes a track under the RSU whose
range updated it last).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from rfidnav.schemas.topics import topic
from rfidnav.services.common.config import LoadedProfile, load_profile

MAP, SCENE, TRACKS, RANGES = "map!rfidnav", "3D!rfidnav", "Plot!tracks", "Plot!ranges"


def layout(profile: LoadedProfile) -> dict[str, Any]:
    site = profile.site
    site_id = site.site_id
    epcs = sorted(profile.fleet().values()) if profile.fleet() else []
    rsus = [rsu.rsu_id for rsu in site.rsus]
    origin = site.roads[0].origin

    def series(key: str, field: str, label: str) -> dict[str, Any]:
        return {"value": f'"{key}".{field}', "enabled": True, "timestampMethod": "receiveTime", "label": label}

    track_paths = [
        series(topic("track").key(site=site_id, rsu=rsu, epc=epc), "s_m", f"s {epc[-4:]} ({rsu})")
        for rsu in rsus
        for epc in epcs
    ]
    range_paths = [
        series(topic("range").key(site=site_id, rsu=rsu.rsu_id, antenna=a.antenna_id, epc=epc), "range_m",
               f"range {epc[-4:]} ({rsu.rsu_id}/{a.antenna_id})")
        for rsu in site.rsus
        for a in rsu.antennas
        for epc in epcs
    ]  # fmt: skip
    scene_topics = {topic("scene").key(site=site_id, rsu=rsu): {"visible": True} for rsu in rsus}
    return {
        "configById": {
            MAP: {
                "center": {"lat": origin.latitude_deg, "lon": origin.longitude_deg},
                "zoomLevel": 18,
                "layer": "map",
                "disabledTopics": [],
            },
            SCENE: {
                "followMode": "follow-pose",
                "followTf": "map",
                "scene": {"enableStats": False},
                "topics": scene_topics,
                "cameraState": {"distance": 120, "perspective": True, "phi": 50, "thetaOffset": 45},
            },
            TRACKS: {"title": "fused along-road position s (m)", "paths": track_paths, "showLegend": True},
            RANGES: {"title": "range to each tag (m)", "paths": range_paths, "showLegend": True},
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "direction": "column",
            "splitPercentage": 55,
            "first": {"direction": "row", "first": MAP, "second": SCENE},
            "second": {"direction": "row", "first": TRACKS, "second": RANGES},
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--profile", default="sim")
    args = parser.parse_args(argv)
    json.dump(layout(load_profile(args.profile)), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
