"""``rfidnav report RUN.mcap --out DIR``: figures drawn from a recording, and an HTML page that a
real browser opens with every image loaded."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from rfidnav.cli import main
from rfidnav.report import read_mcap_timed
from rfidnav.report_figures import write_report

RECORDING = Path(__file__).parent / "data" / "replay-default-seed.mcap"
FIGURES = ["range_vs_time", "errors", "tracks", "lanes", "rates"]


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "run"
    assert main(["report", str(RECORDING), "--out", str(out)]) == 0
    return out


def test_a_sim_recording_gets_every_figure_as_png_and_svg(report_dir):
    import matplotlib.image

    for stem in FIGURES:
        image = matplotlib.image.imread(report_dir / f"{stem}.png")
        assert image.shape[0] > 200 and image.shape[1] > 400, stem
        assert image.std() > 0.01, f"{stem}.png is blank"
        assert (report_dir / f"{stem}.svg").read_text().lstrip().startswith("<?xml"), stem
    page = (report_dir / "index.html").read_text()
    assert all(f'src="{stem}.png"' in page for stem in FIGURES)
    assert "lane-correct rate" in page and "Not drawn" not in page


def test_a_recording_without_ground_truth_says_which_figures_it_left_out(tmp_path):
    """A field run has no truth: no empty axes, and the page says why."""
    records = [r for r in read_mcap_timed(RECORDING) if r.name != "truth"]
    page = write_report(records, tmp_path)
    drawn = [f.stem for f in page.figures]
    assert "errors" not in drawn and "range_vs_time" in drawn and "rates" in drawn
    assert any("ground truth" in why for _, why in page.left_out)
    assert "Not drawn" in page.index.read_text() and not (tmp_path / "errors.png").exists()


def test_an_existing_report_is_kept_unless_forced(report_dir, capsys):
    before = (report_dir / "index.html").stat().st_mtime_ns
    assert main(["report", str(RECORDING), "--out", str(report_dir)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (report_dir / "index.html").stat().st_mtime_ns == before
    assert main(["report", str(RECORDING), "--out", str(report_dir), "--force"]) == 0


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def test_the_page_opens_in_a_headless_browser_with_every_image_loaded(report_dir):
    """Playwright drives the system's Chromium (``.ci/run`` installs it); CI must not skip this."""
    browser_path = _chromium()
    if browser_path is None:
        if os.environ.get("CI"):
            pytest.fail("no Chromium on a CI machine: .ci/run should have installed it")
        pytest.skip("no Chromium here (apt install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=browser_path, args=["--no-sandbox"])
        try:
            tab = browser.new_page()
            failed: list[str] = []
            tab.on("requestfailed", lambda request: failed.append(request.url))
            tab.goto((report_dir / "index.html").as_uri(), wait_until="load")
            images = tab.eval_on_selector_all(
                "img", "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth, e.naturalHeight])"
            )
            title = tab.title()
        finally:
            browser.close()
    assert not failed, failed
    assert sorted(src for src, *_ in images) == sorted(f"{stem}.png" for stem in FIGURES)
    assert all(complete and width > 400 and height > 200 for _, complete, width, height in images), images
    assert "rfidnav report" in title


def test_the_summary_keeps_benign_counts_apart_explains_the_flags_and_skips_what_has_no_data():
    import io

    from rich.console import Console

    from rfidnav.report import read_mcap, summarize
    from rfidnav.summary import render

    def text(records) -> str:
        console = Console(file=io.StringIO(), width=200)
        render(summarize(records), console)
        return console.file.getvalue()

    health = {"service": "ranging", "instance": "vm", "rejected": {"superseded_velocity": 7, "duplicate": 2}}
    sim = text([*read_mcap(RECORDING), ("health", health)])
    row = next(line for line in sim.splitlines() if "ranging/vm" in line)
    assert "duplicate=2" in row and row.index("duplicate=2") < row.index("superseded_velocity=7")
    assert "the newer is used" in sim and "ambiguous:" in sim and "warming_up:" in sim
    field = text([(n, m) for n, m in read_mcap(RECORDING) if n != "truth"])
    assert "no simulator ground truth" in field and "RMSE" not in field
    assert "no service health in this recording" in field


def test_the_bumper_line_counts_the_passed_tags_read_not_reads_against_passes():
    """A tag read ahead of its station (the read area reaches in front of the antenna) is no
    tag passed: counted against the passes, one such read hid a missed tag ("35 tags read of
    34 passed"); the simulator's final status names the tags passed."""
    import io

    from rich.console import Console

    from rfidnav.report import summarize
    from rfidnav.summary import render

    def attempt(epcs: list[str]) -> tuple[str, dict]:
        return "read_attempt", {"vehicle_id": "veh3", "time_s": 1.0, "epcs": epcs, "planned": True}

    status = {"finished": True, "bumper_tags_passed": {"veh3": ["A", "B", "D"]}}
    report = summarize([attempt(["A"]), attempt([]), attempt(["B"]), attempt(["C"]), ("sim_status", status)])
    bumper = report.bumper["veh3"]
    assert (bumper.tags_read, bumper.tags_passed_read) == (3, 2)
    console = Console(file=io.StringIO(), width=200)
    render(report, console)
    line = next(row for row in console.file.getvalue().splitlines() if row.startswith("bumper reader veh3"))
    assert "2 of 3 tags passed read (+1 read ahead of their station)" in line, line
