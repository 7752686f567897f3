"""``tdcr`` itself: every command is listed, an unknown one is named with all of them, and
``--version`` prints the installed version."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version

import pytest

from tdcr.cli import COMMANDS, main

NINE = ("demo", "run", "calibrate", "sim", "doctor", "runs", "report", "experiment",
        "check-rig")


def test_help_lists_every_command_with_one_line_each(capsys):
    assert set(COMMANDS) == set(NINE)
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    lines = {line.split()[0]: line for line in out.splitlines()
             if line.startswith("  ") and line.split() and line.split()[0] in NINE}
    assert set(lines) == set(NINE), out
    assert all(len(line.split()) > 2 for line in lines.values())  # each has its help text


def test_an_unknown_command_names_all_of_them(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bogus"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "'bogus'" in err
    for name in NINE:
        assert f"'{name}'" in err, err


def test_version_is_the_installed_package_version():
    proc = subprocess.run([sys.executable, "-m", "tdcr.cli", "--version"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"tdcr-control {version('tdcr-control')}"


@pytest.mark.parametrize("name", ["run", "calibrate", "doctor", "runs", "report", "experiment"])
def test_a_delegated_command_shows_its_own_options(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert f"tdcr {name}" in capsys.readouterr().out


def test_a_bad_rig_file_is_refused_before_the_command_imports_torch(tmp_path):
    """``tdcr calibrate`` and ``tdcr sim`` check ``--rig`` before their modules (torch, scipy)
    are imported: a typo in the rig file is refused at once, with the same message; a good rig
    file goes on to the command (here its parser, which names the bogus option)."""
    from _sim import ROOT, bad_rig, tdcr_in_a_fresh_interpreter

    from controller.rig_config import default_rig_path

    bad = bad_rig(tmp_path / "bad.toml")
    codes, loaded, err = tdcr_in_a_fresh_interpreter(
        [["calibrate", "--rig", str(bad)], ["sim", f"--rig={bad}"]], ("torch", "scipy"))
    assert codes == [2, 2] and loaded == [], (codes, loaded, err[-2000:])
    assert err.count("tdcr: bad rig file:") == 2 and "rate_hz" in err
    good = subprocess.run([sys.executable, "-m", "tdcr.cli", "sim", "--rig",
                           str(default_rig_path()), "--bogus"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert good.returncode == 2 and "--bogus" in good.stderr, good.stderr[-2000:]
