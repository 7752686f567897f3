"""``tdcr run`` exit status for bad input (2), before anything starts; the safety stop (3) is
tested with the drive faults in tests/test_run.py, a complete run (0) throughout."""

from __future__ import annotations

import json

import pytest
from _sim import bad_rig, tdcr_in_a_fresh_interpreter

from controller.rig_config import default_rig_path
from tdcr.exit_status import EXIT_CODES
from tdcr.run_args import main


def test_exit_codes_are_documented_in_the_help(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "exit status:" in text
    for code, meaning in EXIT_CODES.items():
        assert f"  {code}  {meaning.split()[0]}" in text
    assert set(EXIT_CODES) == {0, 1, 2, 3, 4}


def test_contradicting_options_are_bad_input(tmp_path, capsys):
    rc = main(["--quiet", "--out", str(tmp_path / "run")])
    assert rc == 2
    assert "give one of --bundle DIR" in capsys.readouterr().err
    rc = main(["--quiet", "--calibrate", "--calibration", "c.json", "--out", str(tmp_path / "r2")])
    assert rc == 2
    assert "--calibration and --calibrate" in capsys.readouterr().err


def test_a_bad_rig_file_trajectory_or_bus_is_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(default_rig_path().read_text().replace("rate_hz = 250.0", "rate_hz = -1.0"))
    assert main(["--rig", str(bad), "--calibrate", "--out", str(tmp_path / "a")]) == 2
    assert "bad rig file" in capsys.readouterr().err
    # the refusal is on record in the named folder, as every other way a run ends
    refused = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert refused["stop"]["reason"] == "BAD_INPUT" and "rate_hz" in refused["stop"]["text"]
    assert main(["--calibrate", "--trajectory", "spiral", "--out", str(tmp_path / "b")]) == 2
    assert "spiral" in capsys.readouterr().err
    assert main(["--bundle", str(tmp_path / "nothing"), "--out", str(tmp_path / "c")]) == 2
    assert "nothing" in capsys.readouterr().err
    assert main(["--calibrate", "--no-learning", "--bus", "can0", "--out", str(tmp_path / "d")]) \
        == 2
    assert "has no scheme" in capsys.readouterr().err


def test_a_bad_rig_file_or_size_is_refused_before_torch_is_imported(tmp_path):
    """``tdcr run`` checks the rig file, ``--set`` and the trajectory's sizes before it imports
    the controller: a typo is refused in a fraction of a second, not after torch's 3 s."""
    bad = bad_rig(tmp_path / "bad.toml")
    codes, loaded, err = tdcr_in_a_fresh_interpreter(
        [["run", "--rig", str(bad), "--calibrate"],
         ["run", "--calibrate", "--trajectory", "circle:diameter_mm=wide"],
         ["run", "--calibrate", "--set", "loop.rate_hz=-1"]], ("torch",))
    assert codes == [2, 2, 2] and loaded == [], (codes, loaded, err[-2000:])
    assert "rate_hz" in err and "diameter_mm=wide" in err


def test_a_bad_trajectory_size_is_bad_input(tmp_path, capsys):
    for item, said in (("diameter_mm", "expected KEY=MM"), ("diameter_mm=wide", "KEY=MM"),
                       ("loop_period_s=5", "--loop-period-s"), ("radius_mm=40", "radius_mm"),
                       ("diameter_mm=-3", "diameter_mm")):
        assert main(["--calibrate", "--trajectory-size", item,
                     "--out", str(tmp_path / "x")]) == 2, item
        assert said in capsys.readouterr().err, item


def test_trajectory_size_parses_to_mm():
    from tdcr.run_args import parse_trajectory_size

    assert parse_trajectory_size(["diameter_mm=90", " width_mm = 12.5"]) == {
        "diameter_mm": 90.0, "width_mm": 12.5}
    assert parse_trajectory_size([]) == {}


def test_what_was_lost_is_said_in_words():
    """Defect 7: counters of lost or refused things reach the summary's ``problems``."""
    from tdcr.run import _problems

    summary = {"records": {"run_log_dropped": 0, "drives_tx_dropped": 3, "drives_rx_bad": 0},
               "tracker": {"crc_errors": 2, "timeouts": 0}, "can_log": {"dropped": 1},
               "learner": {"counts": {"rejected": 4.0, "errors": 0.0}}}
    said = _problems(summary)
    assert said == ["3 CAN frames the drives' driver could not send",
                    "2 tracker replies with a CRC error", "1 CAN frames not written to can.log",
                    "4 learner candidates refused"]
    assert _problems({"records": {}, "tracker": {}}) == []


def test_a_malformed_path_file_is_one_line_naming_line_and_column(tmp_path, capsys):
    bad = tmp_path / "my_path.csv"
    bad.write_text("x_mm,y_mm\n10,0\n0,1O\n-10,0\n")
    assert main(["--trajectory", str(bad), "--calibrate", "--out", str(tmp_path / "a")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("tdcr run:")]
    assert err == [f"tdcr run: {bad}: line 3, column 2 (y_mm): '1O' is not a number"], err
    refused = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert refused["stop"]["reason"] == "BAD_INPUT" and refused["phase"] == "set-up"



def test_a_shape_takes_its_sizes_in_the_trajectory_argument(tmp_path, capsys):
    from tdcr.run_args import parse_trajectory_spec

    assert parse_trajectory_spec("circle:diameter_mm=80") == ("circle", {"diameter_mm": 80.0})
    assert parse_trajectory_spec("rectangle:width_mm=120, height_mm=80") == (
        "rectangle", {"width_mm": 120.0, "height_mm": 80.0})
    assert parse_trajectory_spec("circle") == ("circle", {})
    assert parse_trajectory_spec("examples/raster.csv") == ("examples/raster.csv", {})
    for spec, said in (("circle:", "no size after ':'"),
                       ("circle:diameter_mm", "--trajectory circle: 'diameter_mm': expected "
                        "KEY=MM"),
                       ("circle:radius_mm=40", "no parameter 'radius_mm'")):
        assert main(["--calibrate", "--trajectory", spec, "--out", str(tmp_path / "x")]) == 2
        assert said in capsys.readouterr().err, spec
    assert main(["--calibrate", "--trajectory", "circle:diameter_mm=80", "--trajectory-size",
                 "diameter_mm=90", "--out", str(tmp_path / "y")]) == 2
    assert "given both" in capsys.readouterr().err


def test_an_open_path_refuses_a_loop_count(tmp_path, capsys):
    path = tmp_path / "line.csv"
    path.write_text("# path: open\nx_mm,y_mm\n-40,0\n40,0\n")
    assert main(["--calibrate", "--trajectory", str(path), "--loops", "3",
                 "--out", str(tmp_path / "a")]) == 2
    assert f"{path}: an open path runs once; leave out --loops" in capsys.readouterr().err
