"""Pictures of a recorded run, and an HTML page that puts them beside the summary tables.

``rfidnav report RUN.mcap --out DIR`` writes, from the recording alone:

- ``range_vs_time``: each antenna's range estimates of a few tags against the true range (the
  thesis's Figs. 3.1-3.4 are this plot), ok estimates with their 2-sigma band, flagged ones apart;
- ``errors``: histograms of the range error (ok and flagged), the fused along-road error and the
  lane-positioning error;
- ``tracks``: fused along-road position over time by lane, the truth beside it;
- ``lanes``: each vehicle's lane over time, from lane positioning and from the fused tracks,
  against the true lane;
- ``rates``: messages per second per topic over the recording's log time, with the longest gap.

Each figure is written as PNG (to look at) and SVG (to put in a paper). A figure whose data the
recording does not hold (a field run has no ``truth``) is left out and the page says why, rather
than drawing empty axes. Matplotlib draws off-screen (the Agg backend): no display is needed.
"""

from __future__ import annotations

import html
import io
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rfidnav.report import (
    RunReport,
    TimedRecord,
    Truth,
    lane_position_errors_against,
    range_errors_against,
    summarize,
    track_errors_against,
)
from rfidnav.schemas.topics import TOPICS

MAX_RANGE_PANELS = 4  # tags x antennas drawn in range_vs_time (the busiest ones)
RATE_BIN_S = 1.0


@dataclass
class Figure:
    stem: str
    title: str
    caption: str


@dataclass
class ReportPage:
    directory: Path
    figures: list[Figure] = field(default_factory=list)
    left_out: list[tuple[str, str]] = field(default_factory=list)  # (figure title, why)

    @property
    def index(self) -> Path:
        return self.directory / "index.html"


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # off-screen, whatever the user's default backend is
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, page: ReportPage, stem: str, title: str, caption: str) -> None:
    fig.tight_layout()
    for suffix in ("png", "svg"):
        fig.savefig(page.directory / f"{stem}.{suffix}", dpi=110)
    plt.close(fig)
    page.figures.append(Figure(stem, title, caption))


def _range_figure(plt, records: dict[str, list[TimedRecord]], truth: Truth, page: ReportPage) -> None:
    title = "Range against time"
    by_link: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in records["range"]:
        m = record.message
        by_link[(m["epc"], f"{m['rsu_id']}/{m['antenna_id']}")].append(m)
    if not by_link:
        page.left_out.append((title, "the recording has no range estimates"))
        return
    links = sorted(by_link, key=lambda k: -len(by_link[k]))[:MAX_RANGE_PANELS]
    fig, axes = plt.subplots(len(links), 1, figsize=(9, 2.6 * len(links)), squeeze=False)
    for ax, (epc, antenna) in zip(axes[:, 0], links):
        estimates = sorted(by_link[(epc, antenna)], key=lambda m: m["time_s"])
        t = np.array([m["time_s"] for m in estimates])
        r = np.array([m["range_m"] for m in estimates])
        sigma = np.array([m["sigma_m"] for m in estimates])
        ok = np.array(["ok" in m.get("quality", []) for m in estimates])
        series = truth.by_epc.get(epc)
        if series:
            true_t = np.array([s["time_s"] for s in series])
            true_r = np.array([s["ranges_m"].get(antenna, np.nan) for s in series], dtype=float)
            ax.plot(true_t, true_r, color="black", lw=1.2, label="true range")
        ax.fill_between(
            t, r - 2 * sigma, r + 2 * sigma, where=ok, color="tab:blue", alpha=0.2, lw=0, label="ok: 2 sigma"
        )
        ax.plot(t[ok], r[ok], ".", color="tab:blue", ms=3, label="ok")
        ax.plot(t[~ok], r[~ok], "x", color="tab:grey", ms=3, label="flagged (ambiguous, warming up ...)")
        top = np.nanmax(np.where(ok, r + 2 * sigma, r)) if r.size else 1.0
        ax.set_ylim(0, min(top * 1.1 + 1, 80))
        ax.set_title(f"tag {epc[-8:]} at antenna {antenna}", fontsize=9)
        ax.set_ylabel("range, m")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time, s")
    axes[0, 0].legend(fontsize=7, loc="best")
    caption = (
        "Each panel is one tag seen by one antenna (the busiest links). Dots are estimates flagged ok, "
        "with their 2-sigma band; crosses are estimates flagged ambiguous or warming up, which a user should not trust."
        + ("" if truth.by_epc else " The recording has no ground truth.")
    )
    _save(plt, fig, page, "range_vs_time", title, caption)


def _errors(records: dict[str, list[TimedRecord]], truth: Truth) -> dict[str, list[float]]:
    out: dict[str, list[float]] = defaultdict(list)
    for est, error, _ in range_errors_against((r.message for r in records["range"]), truth):
        out["range, ok" if "ok" in est.get("quality", []) else "range, flagged"].append(error)
    out["fused track s"] = [e for _, e, _ in track_errors_against((r.message for r in records["track"]), truth)]
    positions = (r.message for r in records["lane_position"])
    out["lane positioning s"] = [e for _, e, _ in lane_position_errors_against(positions, truth)]
    return out


def _error_figure(plt, records: dict[str, list[TimedRecord]], truth: Truth, page: ReportPage) -> None:
    title = "Error histograms"
    errors = {k: np.asarray(v) for k, v in _errors(records, truth).items() if v}
    if not errors:
        page.left_out.append((title, "no estimate could be compared with ground truth (a field run has none)"))
        return
    panels = [k for k in ("range, ok", "range, flagged", "fused track s", "lane positioning s") if k in errors]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.0), squeeze=False)
    for ax, name in zip(axes[0], panels):
        e = errors[name]
        # clip the axis at the 99th percentile so one wild estimate does not hide the rest; the
        # count beyond it is written on the plot
        limit = max(float(np.percentile(np.abs(e), 99)), 0.05)
        inside = e[np.abs(e) <= limit]
        ax.hist(inside, bins=40, color="tab:red" if "flagged" in name else "tab:blue", alpha=0.8)
        rmse = float(np.sqrt(np.mean(e**2)))
        ax.set_title(f"{name}\nn={e.size}, RMSE {rmse:.3f} m", fontsize=9)
        ax.set_xlabel("error, m")
        beyond = e.size - inside.size
        if beyond:
            ax.text(
                0.98,
                0.95,
                f"{beyond} beyond \u00b1{limit:.2f} m",
                ha="right",
                va="top",
                transform=ax.transAxes,
                fontsize=7,
            )
        ax.grid(alpha=0.3)
    caption = "Estimate minus truth. The axes stop at the 99th percentile of |error|; what lies beyond is counted."
    _save(plt, fig, page, "errors", title, caption)


def _lane_colors(plt):
    return plt.get_cmap("tab10")


def _track_figure(plt, records: dict[str, list[TimedRecord]], truth: Truth, page: ReportPage) -> None:
    title = "Fused tracks along the road"
    tracks: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for record in records["track"]:
        tracks[record.message["epc"]].append(record.message)
    if not tracks:
        page.left_out.append((title, "the recording has no fused tracks"))
        return
    colors = _lane_colors(plt)
    fig, ax = plt.subplots(figsize=(9, 4))
    lanes_seen: set[int] = set()
    for epc, series in sorted(tracks.items()):
        series.sort(key=lambda m: m["time_s"])
        t = np.array([m["time_s"] for m in series])
        s = np.array([m["s_m"] for m in series])
        lane = np.array([m["lane"] for m in series])
        for value in np.unique(lane):
            mask = lane == value
            label = None if int(value) in lanes_seen else f"track, lane {int(value)}"
            lanes_seen.add(int(value))
            ax.plot(t[mask], s[mask], ".", ms=3, color=colors(int(value) % 10), label=label)
        true = truth.by_epc.get(epc)
        if true:
            ax.plot([x["time_s"] for x in true], [x["s_m"] for x in true], "-", color="black", lw=0.7, alpha=0.6)
    ax.plot([], [], "-", color="black", lw=0.7, label="truth")
    ax.set_xlabel("time, s")
    ax.set_ylabel("along-road position s, m")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    caption = (
        "Each vehicle's fused along-road position, coloured by the lane fusion puts it in; black lines are the truth."
    )
    _save(plt, fig, page, "tracks", title, caption)


def _lane_figure(plt, records: dict[str, list[TimedRecord]], truth: Truth, page: ReportPage) -> None:
    title = "Lane timeline"
    by_vehicle: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for record in records["lane_position"]:
        by_vehicle[record.message["vehicle_id"]].append(record.message)
    tracked: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for record in records["track"]:
        if record.message.get("vehicle_id"):
            tracked[record.message["vehicle_id"]].append(record.message)
    vehicles = sorted(set(by_vehicle) | set(tracked) | set(truth.by_vehicle))
    if not by_vehicle and not tracked:
        page.left_out.append((title, "the recording has no lane positions and no fused tracks"))
        return
    fig, axes = plt.subplots(len(vehicles), 1, figsize=(9, 1.6 * len(vehicles) + 0.6), squeeze=False, sharex=True)
    for ax, vehicle in zip(axes[:, 0], vehicles):
        true = truth.by_vehicle.get(vehicle)
        if true:
            ax.step(
                [x["time_s"] for x in true],
                [x["lane"] for x in true],
                where="post",
                color="black",
                lw=2.5,
                alpha=0.35,
                label="true lane",
            )
        if by_vehicle.get(vehicle):
            series = sorted(by_vehicle[vehicle], key=lambda m: m["time_s"])
            ax.plot(
                [m["time_s"] for m in series],
                [m["lane"] for m in series],
                "o",
                ms=3,
                color="tab:green",
                label="lane positioning (vehicle)",
            )
        if tracked.get(vehicle):
            series = sorted(tracked[vehicle], key=lambda m: m["time_s"])
            ax.plot(
                [m["time_s"] for m in series],
                [m["lane"] + 0.12 for m in series],
                ".",
                ms=2,
                color="tab:purple",
                label="fused track (RSU)",
            )
        lanes = [m["lane"] for m in by_vehicle.get(vehicle, []) + tracked.get(vehicle, []) + (true or [])]
        low, high = (min(lanes), max(lanes)) if lanes else (0, 0)
        ax.set_ylim(low - 0.5, high + 0.5)
        ax.set_yticks(range(low, high + 1))
        ax.set_ylabel(f"{vehicle}\nlane", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time, s")
    caption = (
        "The lane each vehicle is placed in over time, by the vehicle's own lane positioning and by "
        "the RSU's fused track (drawn slightly above), against the true lane."
    )
    _save(plt, fig, page, "lanes", title, caption)


def _rate_figure(plt, records: dict[str, list[TimedRecord]], page: ReportPage) -> list[tuple[str, int, float, float]]:
    """Messages per second per topic; returns (topic, messages, mean rate, longest gap) rows."""
    title = "Message rates"
    times = {name: np.sort([r.log_time_s for r in rs]) for name, rs in records.items() if rs}
    if not times:
        page.left_out.append((title, "the recording holds no messages"))
        return []
    clock = "log time"
    if max(float(t[-1] - t[0]) for t in times.values()) < RATE_BIN_S:
        # a recording written with synthetic log times (a test's, a converter's): the messages'
        # own time stamps are the only clock there is
        stamped = {
            name: np.sort([r.message["time_s"] for r in rs if isinstance(r.message.get("time_s"), (int, float))])
            for name, rs in records.items()
        }
        times = {name: t for name, t in stamped.items() if t.size}
        clock = "message time (time_s; the log times span under a second)"
    start = min(float(t[0]) for t in times.values())
    end = max(float(t[-1]) for t in times.values())
    edges = np.arange(start, end + RATE_BIN_S, RATE_BIN_S)
    rows = []
    fig, ax = plt.subplots(figsize=(9, 4))
    for name, t in sorted(times.items(), key=lambda kv: -kv[1].size):
        counts, _ = np.histogram(t, bins=edges) if edges.size > 1 else (np.array([t.size]), None)
        ax.plot(edges[:-1] - start if edges.size > 1 else [0.0], counts / RATE_BIN_S, lw=1, label=name)
        gap = float(np.max(np.diff(t))) if t.size > 1 else 0.0
        duration = max(float(t[-1] - t[0]), 1e-9)
        rows.append((name, int(t.size), t.size / duration if t.size > 1 else 0.0, gap))
    ax.set_yscale("log")
    ax.set_xlabel(f"{clock} since the first message, s")
    ax.set_ylabel("messages / s")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3, which="both")
    caption = (
        f"Messages per second of {clock} per topic ({RATE_BIN_S:g} s bins). A dip to nothing is a gap: "
        "the table below gives each topic's longest."
    )
    _save(plt, fig, page, "rates", title, caption)
    return rows


def _summary_html(report: RunReport) -> str:
    """The terminal summary's tables (rich), as HTML with its own inline styles."""
    from rich.console import Console

    from rfidnav.summary import render

    console = Console(record=True, file=io.StringIO(), width=140)
    render(report, console)
    return console.export_html(inline_styles=True, code_format='<pre style="font-size:12px">{code}</pre>')


def _page(page: ReportPage, source: str, report: RunReport, rates: list[tuple[str, int, float, float]]) -> str:
    e = html.escape
    parts = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>rfidnav report: {e(source)}</title>",
        "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
        "img{max-width:100%;border:1px solid #ddd}figcaption{font-size:0.9em;color:#444;margin:0.3em 0 1.5em}"
        "table.rates td,table.rates th{padding:2px 10px;text-align:right}"
        "table.rates td:first-child{text-align:left}</style>",
        "</head><body>",
        f"<h1>rfidnav report</h1><p>Recording: <code>{e(source)}</code></p>",
        "<h2>Summary</h2>",
        _summary_html(report),
    ]
    for figure in page.figures:
        parts += [
            f'<h2 id="{figure.stem}">{e(figure.title)}</h2>',
            f'<figure><img src="{figure.stem}.png" alt="{e(figure.title)}">',
            f'<figcaption>{e(figure.caption)} (<a href="{figure.stem}.svg">SVG</a>)</figcaption></figure>',
        ]
        if figure.stem == "rates" and rates:
            parts.append(
                '<table class="rates"><tr><th>topic</th><th>messages</th><th>mean / s</th><th>longest gap, s</th></tr>'
            )
            parts += [f"<tr><td>{e(n)}</td><td>{c}</td><td>{r:.1f}</td><td>{g:.2f}</td></tr>" for n, c, r, g in rates]
            parts.append("</table>")
    if page.left_out:
        parts.append("<h2>Not drawn</h2><ul>")
        parts += [f"<li>{e(title)}: {e(why)}</li>" for title, why in page.left_out]
        parts.append("</ul>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(records: Iterable[TimedRecord], directory: str | Path, source: str = "") -> ReportPage:
    """Draw every figure the records allow into ``directory`` (made if missing) and write the
    page that shows them, ``index.html``."""
    page = ReportPage(Path(directory))
    page.directory.mkdir(parents=True, exist_ok=True)
    by_name: dict[str, list[TimedRecord]] = defaultdict(list)
    for record in records:
        by_name[record.name].append(record)
    known = {t.name for t in TOPICS}
    truth = Truth([r.message for r in by_name["truth"]])
    report = summarize((r.name, r.message) for name in by_name for r in by_name[name])
    plt = _plt()
    _range_figure(plt, by_name, truth, page)
    _error_figure(plt, by_name, truth, page)
    _track_figure(plt, by_name, truth, page)
    _lane_figure(plt, by_name, truth, page)
    rates = _rate_figure(plt, {k: v for k, v in by_name.items() if k in known}, page)
    page.index.write_text(_page(page, source, report, rates), encoding="utf-8")
    return page
