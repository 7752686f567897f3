"""docs/deploy.md's steps that need root or a fresh PC, exercised here as far as a test can:
the venv puts the real ``tdcr`` on PATH (section 1), the quick start refuses unknown commands,
and section 8's service install, staged under a temporary root, gives the unit exactly the rig
file, bundle, user, groups and folders it names."""

from __future__ import annotations

import configparser
import itertools
import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from calibration.bundle import load_bundle
from controller.rig_config import load_rig

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "deploy.md"
PROJECT = "/opt/tdcr-control"  # where the unit expects the project


def _section(title: str) -> str:
    text = GUIDE.read_text()
    start = text.index(f"## {title}")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def _sh_lines(section: str) -> list[str]:
    lines, inside = [], False
    for line in section.splitlines():
        if line.startswith("```"):
            inside = line.strip() == "```sh"
            continue
        if inside and line.strip():
            lines.append(line.strip())
    return lines


def _unit(path: Path) -> dict[str, dict[str, str]]:
    cp = configparser.ConfigParser(interpolation=None, strict=True)
    cp.optionxform = str
    cp.read_string(path.read_text())
    return {s: dict(cp[s]) for s in cp.sections()}


def test_activate_puts_the_installed_tdcr_on_path():
    if not (ROOT / ".venv" / "bin" / "activate").exists():
        pytest.skip("no .venv here (./quickstart test makes it)")
    assert "source .venv/bin/activate" in _sh_lines(_section("1. Install"))
    rig = ROOT / "controller" / "rigs" / "default.toml"
    res = subprocess.run(["bash", "-c", f"source .venv/bin/activate && command -v tdcr && "
                          f"tdcr check-rig {shlex.quote(str(rig))}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    first, *rest = res.stdout.splitlines()
    assert Path(first) == ROOT / ".venv" / "bin" / "tdcr"
    assert any("is valid" in line for line in rest)


def test_quickstart_knows_test_and_refuses_the_rest():
    qs = ROOT / "quickstart"
    assert "./quickstart test" in _sh_lines(_section("1. Install"))
    assert os.access(qs, os.X_OK)
    subprocess.run(["bash", "-n", str(qs)], check=True)
    res = subprocess.run([str(qs), "nonsense"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 2 and "demo|test" in res.stderr
    assert "exec ./quickstart test" in (ROOT / ".ci" / "run").read_text()


def _stage(cmd: str, stage: Path) -> str:
    """A root command of the guide for a staging root: no sudo, /etc and /var under it."""
    cmd = cmd.replace("sudo ", "")
    for top in ("/etc/", "/var/"):
        cmd = cmd.replace(f" {top}", f" {stage}{top}")
    return cmd


def test_service_install_staged_matches_the_unit(sim_bundle, tmp_path):
    """Section 8 under a temporary root, from the lab folder of ``tdcr calibrate``: the copied
    bundle still loads (its ``current`` link is relative), the unit finds its rig file, bundle,
    working folder, scripts and user; systemctl and journalctl name the installed unit."""
    cmds = _sh_lines(_section("8. As a service"))
    cwd, rig_path = sim_bundle["cwd"], sim_bundle["rig_path"]
    if not (cwd / "deploy").exists():
        (cwd / "deploy").symlink_to(ROOT / "deploy")
    stage = tmp_path / "root"
    (stage / "etc" / "systemd" / "system").mkdir(parents=True)  # there on any systemd PC
    useradd = shlex.split(cmds[0])
    assert useradd[:2] == ["sudo", "useradd"], cmds[0]
    opts = dict(itertools.pairwise(useradd[2:]))  # each option with the word after it
    home, user = opts["--home-dir"], useradd[-1]
    assert "--create-home" in useradd and "--system" in useradd
    (stage / home.lstrip("/")).mkdir(parents=True)  # what --create-home does
    run_here = [c for c in cmds[1:] if not c.startswith(("sudo systemctl", "journalctl"))]
    script = "set -e\n" + "\n".join(_stage(c.split(" && sudo chown")[0], stage)
                                    for c in run_here)
    res = subprocess.run(["bash", "-c", script], cwd=cwd, capture_output=True, text=True,
                         env=dict(os.environ, RIG=str(rig_path)), timeout=60)
    assert res.returncode == 0, res.stderr
    installed = list((stage / "etc" / "systemd" / "system").iterdir())
    assert [p.name for p in installed] == ["tdcr-run.service"]
    unit = _unit(installed[0])
    svc = unit["Service"]
    # user, groups, home: what useradd and chown make
    assert svc["User"] == user and svc["Group"] == opts["--gid"]
    assert svc["SupplementaryGroups"].split() == opts["--groups"].split(",")
    chown = next(c for c in cmds if "chown" in c).split("chown -R ", 1)[1].split()
    assert chown == [f"{svc['User']}:{svc['Group']}", home]
    assert svc["WorkingDirectory"] == home and home in svc["ReadWritePaths"].split()
    # the controller's arguments point at what the install steps put there
    argv = shlex.split(svc["ExecStart"])
    rig_arg, bundle_arg = argv[argv.index("--rig") + 1], argv[argv.index("--bundle") + 1]
    staged_rig = stage / rig_arg.lstrip("/")
    assert staged_rig.read_bytes() == rig_path.read_bytes()
    bundle = load_bundle(stage / bundle_arg.lstrip("/"), load_rig(staged_rig))
    assert stage in bundle.path.resolve().parents  # the copy, not the original
    assert bundle_arg.startswith(home + "/")  # under the folder the service may write
    # the project's own files, where the unit expects the project
    for exe in (argv[0], shlex.split(svc["ExecStartPre"].lstrip("+"))[0]):
        assert exe.startswith(PROJECT + "/")
        rel = exe[len(PROJECT) + 1:]
        if rel.startswith(".venv/") and not (ROOT / ".venv").exists():
            continue
        assert os.access(ROOT / rel, os.X_OK), rel
    doc = unit["Unit"]["Documentation"]
    assert (ROOT / doc.removeprefix(f"file://{PROJECT}/")).exists()
    for c in cmds:
        if c.startswith(("sudo systemctl start", "journalctl")):
            assert shlex.split(c)[-1 if "start" in c else 2] == installed[0].stem, c


def test_udevadm_lookup_command_exists():
    """Section 4's id lookup needs the tracker plugged in; its options are checked here."""
    cmd = "udevadm info --attribute-walk --name=/dev/ttyUSB0"
    assert cmd in _sh_lines(_section("4. The tracker's serial port"))
    tool = shutil.which("udevadm")
    if tool is None:
        pytest.skip("udevadm not installed")
    helptext = subprocess.run([tool, "info", "--help"], capture_output=True, text=True).stdout
    assert "--attribute-walk" in helptext and "--name" in helptext
