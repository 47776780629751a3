"""A user's mistake in a file or a flag is one line naming the file (and line) and what is
wrong, exit code 2, and no traceback; ``--debug`` shows the traceback."""

from __future__ import annotations

import pytest

from rfidnav.cli import main

HEADER = "time_s,antenna,epc,frequency_hz,phase_rad,rssi_dbm\n"


def cases(tmp):
    (tmp / "header_only.csv").write_text(HEADER)
    (tmp / "missing_column.csv").write_text("time_s,antenna\n1.0,1\n")
    (tmp / "text_in_number.csv").write_text(HEADER + "1.0,1,300833b2ddd9014000000001,915e6,abc,-50\n")
    (tmp / "good.csv").write_text(HEADER + "1.0,1,300833b2ddd9014000000001,915e6,1.0,-50\n")
    (tmp / "not_a_site.toml").write_text("roads = 3\n")
    (tmp / "not_toml.toml").write_text("[[[bad\n")
    (tmp / "binary.csv").write_bytes(b"\xff\xfe\x00garbage")
    out = str(tmp / "out")
    return {
        "missing reads file": (["calibrate", str(tmp / "nope.csv"), "--distance", "10", "--out", out], "nope.csv"),
        "header only": (["calibrate", str(tmp / "header_only.csv"), "--distance", "10", "--out", out], "no reads"),
        "missing column": (["range", str(tmp / "missing_column.csv"), "--out", out], "missing columns"),
        "text in a number": (["range", str(tmp / "text_in_number.csv"), "--out", out], "text_in_number.csv:2"),
        "invalid site": (
            ["range", str(tmp / "good.csv"), "--site", str(tmp / "not_a_site.toml"), "--out", out],
            "not_a_site.toml",
        ),  # fmt: skip
        "site not TOML": (
            ["range", str(tmp / "good.csv"), "--site", str(tmp / "not_toml.toml"), "--out", out],
            "not valid TOML",
        ),  # fmt: skip
        "binary CSV": (["range", str(tmp / "binary.csv"), "--out", out], "binary.csv"),
        "missing recording": (["report", str(tmp / "nope.mcap")], "nope.mcap"),
        "not a recording": (["report", str(tmp / "good.csv")], "good.csv: not an MCAP recording"),
        "not a recording to replay": (
            ["replay", str(tmp / "good.csv"), "--through", "ranging,fusion", "--out", out],
            "good.csv: not an MCAP recording",
        ),  # fmt: skip
        "missing export input": (["export", str(tmp / "nope.mcap"), "--out", out], "nope.mcap"),
        "missing velocity file": (
            ["range", str(tmp / "good.csv"), "--velocity", str(tmp / "v.csv"), "--out", out],
            "v.csv",
        ),  # fmt: skip
    }


@pytest.mark.parametrize(
    "case",
    ["missing reads file", "header only", "missing column", "text in a number", "invalid site", "site not TOML",
     "binary CSV", "missing recording", "not a recording", "not a recording to replay", "missing export input",
     "missing velocity file"],
)  # fmt: skip
def test_user_errors_are_one_line_with_exit_code_2(case, tmp_path, capsys):
    argv, expected = cases(tmp_path)[case]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and expected in err, err


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(FileNotFoundError):
        main(["calibrate", str(tmp_path / "nope.csv"), "--distance", "10", "--out", str(tmp_path / "o"), "--debug"])
