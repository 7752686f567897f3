"""``tdcr calibrate`` end to end on ``tdcr sim --lockstep`` (separate processes, cross-process
CAN bus, tracker on a pty) against the simulator's hidden ground truth; the bundle's atomic
write, its checks on load, and SIGINT during data collection."""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.bundle import BundleError, load_bundle, write_bundle
from calibration.collect import CollectionConfig, module_targets, plan, smooth_track
from calibration.registration import axial_tip_error
from controller.kinematics import tip_from_cable_lengths
from controller.records.dataset import Dataset
from controller.rig_config import default_rig_path, load_rig
from simulator.sim_process import SimProcess
from tdcr.sim_check import TIP_CHECK_BEND_RAD, truth_errors
from tests._sim import assert_registration_of_the_built_robot, lockstep_rig

# one worker runs this module: its module fixture is set up once (pytest-xdist, loadgroup)
pytestmark = pytest.mark.xdist_group("calibrate")

ROOT = Path(__file__).resolve().parents[1]
HIDDEN = {
    # the rig file keeps the drawing's axial offset (10.0 mm; the example rig's is touched off)
    "marker_offset_mm = [0.0, 0.0, 11.1]": "marker_offset_mm = [0.0, 0.0, 10.0]",
    "tendon_slack_mm = [0.0, 0.0, 0.0, 0.0]": "tendon_slack_mm = [0.6, 1.0, -0.4, 0.3]",
    "base_in_tracker_mm = [35.0, -20.0, -1200.0]": "base_in_tracker_mm = [-40.0, 70.0, -1150.0]",
    "base_in_tracker_rotvec = [0.05, -0.03, 0.2]": "base_in_tracker_rotvec = [0.1, -0.12, 1.1]",
    # the rig file keeps the drawing's axial offset, 10.0 mm, as a user enters it: the axial
    # offset is not observable (calibration.registration), so its error stays, reported
    "marker_offset_mm = [0.8, -0.5, 11.2]": "marker_offset_mm = [1.1, 0.7, 11.2]",
}
AXIAL_GIVEN_MM, AXIAL_TRUE_MM = 10.0, 11.2
SAMPLES = 200  # shortened collection (the benchmark runs the full 4,025)
SAMPLE_PERIOD_S = "0.15"  # tip at ~80 mm/s (the full collection: ~6 mm/s)


def _rig_file(folder: Path) -> Path:
    text = default_rig_path().read_text()
    for old, new in HIDDEN.items():
        assert old in text, old
        text = text.replace(old, new)
    path = folder / "rig.toml"
    path.write_text(text)
    return path


def _calibrate_cmd(sp: SimProcess, rig: Path, out: Path, samples: int) -> list[str]:
    return [sys.executable, "-m", "tdcr.cli", "calibrate", "--rig", str(rig),
            "--bus", sp.bus, "--tracker-port", sp.pty, "--lockstep", "--out", str(out),
            "--samples", str(samples), "--sample-period-s", SAMPLE_PERIOD_S, "--train", "pretrain",
            "--no-progress"]


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One ``tdcr calibrate`` run with a shortened collection; the bundle root."""
    folder = tmp_path_factory.mktemp("calibrate")
    rig_path = _rig_file(folder)
    out = folder / "bundles-root"
    with SimProcess("--lockstep", "--rig", str(rig_path)) as sp:
        proc = subprocess.run(_calibrate_cmd(sp, rig_path, out, SAMPLES), cwd=ROOT, env=_env(),
                              capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"rig_path": rig_path, "rig": load_rig(rig_path), "out": out, "stdout": proc.stdout}


def test_calibrate_recovers_the_hidden_registration_and_offsets(calibrated):
    rig = calibrated["rig"]
    bundle = load_bundle(calibrated["out"], rig)
    reg = bundle.calibration.registration
    errs = truth_errors(rig, bundle.calibration.zeroing, reg)
    assert errs["pretension_error_mm"] < 0.05, errs
    # the axial offset is the rig file's (not observable): the base origin absorbs its error
    # along the axis (with the robot's length error), and the tip error it leaves at the
    # default circle's bend is the predicted one (within what the figures below allow)
    assert reg.marker_offset_mm[2] == AXIAL_GIVEN_MM
    assert errs["marker_axial_error_mm"] == pytest.approx(AXIAL_GIVEN_MM - AXIAL_TRUE_MM)
    assert_registration_of_the_built_robot(errs)
    side, whole = axial_tip_error(AXIAL_GIVEN_MM - AXIAL_TRUE_MM, TIP_CHECK_BEND_RAD)
    assert abs(errs["tip_error_xy_mm_at_bend"] - side) < 0.3, (errs, side)
    assert abs(errs["tip_error_mm_at_bend"] - whole) < 0.4, (errs, whole)
    # what the registration itself found, with the true axial offset applied to the same fit
    # (as after docs/calibration.md's touch-off): the transform, the lateral offset, the tip
    fixed = truth_errors(rig, bundle.calibration.zeroing,
                         reg.with_marker_axial(AXIAL_TRUE_MM))
    assert_registration_of_the_built_robot(fixed)
    assert fixed["marker_offset_xy_error_mm"] < 0.3, fixed
    # what is left is the built robot's registration bias (tests/_sim.py), not the offset
    assert fixed["tip_error_xy_mm_at_bend"] < 0.45 < side, fixed
    # the defaults the code saw are far from the truth: the calibration found them
    assert np.max(np.abs(np.asarray(bundle.calibration.zero_mm) - 0.2)) > 0.3
    assert str(bundle.path) in calibrated["stdout"]
    files = set(bundle.manifest["files"])
    assert {"rig.toml", "calibration.json", "zeroing.json", "registration.json",
            "dataset.npz", "weights.safetensors", "report.md",
            "figures/registration_residuals.png", "figures/workspace_coverage.png",
            "figures/training_curves.png"} <= files
    assert (bundle.path / "rig.toml").read_bytes() == calibrated["rig_path"].read_bytes()
    report = (bundle.path / "report.md").read_text()
    assert "figures/registration_residuals.png" in report
    assert "not observable" in report and "10.000 mm" in report
    assert (calibrated["out"] / "current").is_symlink()


def test_collected_dataset_matches_the_plant(calibrated):
    """Smoothed tips in B agree with the simulator's plant replayed at the recorded encoders,
    and the cable lengths are the encoders relative to the calibrated zero."""
    from simulator.plant import Plant

    rig = calibrated["rig"]
    bundle = load_bundle(calibrated["out"], rig)
    ds = Dataset.load(bundle.dataset_path)
    ds.check_rig(rig)
    assert SAMPLES - 6 <= len(ds) <= SAMPLES
    assert sorted(set(ds.group.tolist())) == list(range(6))
    zero = np.asarray(bundle.calibration.zero_mm)
    assert np.allclose(ds.lengths_mm, rig.robot.length_mm - (ds.module_mm - zero))
    radius = [np.mean(np.hypot(*ds.tip_mm[ds.group == g, :2].T)) for g in range(6)]
    assert np.all(np.diff(radius) > 5.0), radius
    plant = Plant(rig)
    plant.reset()
    truth, axes = np.zeros((len(ds), 3)), np.zeros((len(ds), 3))
    for k, q in enumerate(ds.module_mm):
        st = plant.move_to(q)
        truth[k], axes[k] = st.tip_mm, st.tip_R[:, 2]
    # as the tracker sees the truth through the registration: its axial offset (the rig
    # file's) moves each tip by -d along the tip axis, d = given - true
    # (calibration.registration), and the registered frame (its own error is the registration
    # test's) maps it as a user's B
    d = AXIAL_GIVEN_MM - AXIAL_TRUE_MM
    reg = bundle.calibration.registration
    tp = rig.plant.tracker
    R_true = Rotation.from_rotvec(tp.base_in_tracker_rotvec).as_matrix()
    seen = reg.to_base((truth - d * axes) @ R_true.T + np.asarray(tp.base_in_tracker_mm))
    err = np.linalg.norm(seen - ds.tip_mm, axis=1)
    # raw tracker noise is 0.25 mm per axis (0.43 mm 3-D); smoothing and timing keep it below
    # (measured ~0.25 mm at this speed; a one-tick timing error adds ~0.3 mm)
    assert np.mean(err) < 0.4, np.mean(err)
    # against the truth itself the axial offset's error is there, d (e_z - tip axis), and the
    # robot's length error, which the base origin takes along e_z
    ez = np.array([0.0, 0.0, 1.0])
    predicted = np.linalg.norm(d * (ez - axes) - rig.plant.length_error_mm * ez, axis=1)
    off = np.mean(np.linalg.norm(truth - ds.tip_mm, axis=1))
    assert abs(off - np.mean(predicted)) < 0.3, (off, np.mean(predicted))
    # the dataset is not the CC model's prediction (the robot is not constant curvature)
    cc = tip_from_cable_lengths(ds.lengths_mm, rig.robot.length_mm, rig.robot.tendon_radius_mm)
    assert np.mean(np.linalg.norm(cc - ds.tip_mm, axis=1)) > 2.0


def _flip_byte(path: Path, at: int = 10) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("name", ["registration.json", "weights.safetensors", "dataset.npz"])
def test_a_tampered_bundle_is_refused(calibrated, tmp_path, name):
    rig = calibrated["rig"]
    src = load_bundle(calibrated["out"], rig).path
    copy = tmp_path / "bundle"
    shutil.copytree(src, copy)
    load_bundle(copy, rig)  # the copy itself is fine
    _flip_byte(copy / name)
    with pytest.raises(BundleError, match=rf"{name}: fails its sha256"):
        load_bundle(copy, rig)


def test_tdcr_run_refuses_a_tampered_bundle(calibrated, tmp_path, capsys):
    from tdcr.run_args import main as run_main

    copy = tmp_path / "bundle"
    shutil.copytree(load_bundle(calibrated["out"], calibrated["rig"]).path, copy)
    _flip_byte(copy / "calibration.json", 30)
    rc = run_main(["--rig", str(calibrated["rig_path"]), "--bundle", str(copy), "--quiet",
                   "--out", str(tmp_path / "run")])
    assert rc == 2
    assert "calibration.json: fails its sha256" in capsys.readouterr().err


def test_a_bundle_from_another_geometry_is_refused(calibrated):
    rig = calibrated["rig"]
    other = dataclasses.replace(rig, robot=dataclasses.replace(rig.robot, tendon_radius_mm=9.0))
    with pytest.raises(BundleError, match=r"manifest.json: .*robot.tendon_radius_mm = 8"):
        load_bundle(calibrated["out"], other)


def test_an_added_or_missing_file_is_refused(calibrated, tmp_path):
    rig = calibrated["rig"]
    copy = tmp_path / "bundle"
    shutil.copytree(load_bundle(calibrated["out"], rig).path, copy)
    (copy / "notes.txt").write_text("x")
    with pytest.raises(BundleError, match=r"notes\.txt: not listed"):
        load_bundle(copy, rig)
    (copy / "notes.txt").unlink()
    (copy / "figures" / "workspace_coverage.png").unlink()
    with pytest.raises(BundleError, match=r"workspace_coverage\.png: listed in the manifest but"):
        load_bundle(copy, rig)


def _reader(stream, q: queue.Queue) -> None:
    for line in stream:
        q.put(line)
    q.put(None)


def test_sigint_during_collection_leaves_the_previous_bundle(calibrated):
    rig = calibrated["rig"]
    out = calibrated["out"]
    before = load_bundle(out, rig)
    names_before = sorted(p.name for p in (out / "bundles").iterdir())
    # the same robot, calibrated with quicker moves and fewer registration poses, at the
    # lockstep tests' rate: this test is about the interrupted collection, not the accuracy
    quick = calibrated["rig_path"].with_name("quick.toml")
    text = calibrated["rig_path"].read_text()
    for old, new in (("move_speed_mm_s = 5.0", "move_speed_mm_s = 10.0"),
                     ("registration_directions = 8", "registration_directions = 4")):
        assert old in text, old
        text = text.replace(old, new)
    quick.write_text(text)
    lockstep_rig(quick, quick)
    with SimProcess("--lockstep", "--rig", str(quick)) as sp:
        proc = subprocess.Popen(_calibrate_cmd(sp, quick, out, 4025),
                                cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=_reader, args=(proc.stderr, lines), daemon=True).start()
        seen = []
        deadline = time.monotonic() + 180
        try:
            while time.monotonic() < deadline:
                line = lines.get(timeout=deadline - time.monotonic())
                assert line is not None, "".join(seen)[-3000:]
                seen.append(line)
                if "collecting" in line:
                    break
            else:
                raise AssertionError("collection never started")
            time.sleep(1.0)  # well inside the collection (several minutes of robot time)
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        while (line := lines.get(timeout=10)) is not None:
            seen.append(line)
    text = "".join(seen)
    assert rc == 130, text[-3000:]
    assert "ramped to the zero" in text and "no bundle written" in text
    # no new bundle, no temporary leftovers, the previous one still current and valid
    assert sorted(p.name for p in (out / "bundles").iterdir()) == names_before
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp-")]
    after = load_bundle(out, rig)
    assert after.path == before.path
    assert after.manifest == before.manifest


def test_write_bundle_is_all_or_nothing(tmp_path):
    rig = load_rig()

    def good(d: Path) -> None:
        (d / "calibration.json").write_text("{}")

    first = write_bundle(tmp_path, rig, good, name="a")
    assert (tmp_path / "current").resolve() == first.resolve()

    def broken(d: Path) -> None:
        (d / "calibration.json").write_text("{}")
        raise RuntimeError("power cut")

    with pytest.raises(RuntimeError, match="power cut"):
        write_bundle(tmp_path, rig, broken, name="b")
    assert sorted(p.name for p in (tmp_path / "bundles").iterdir()) == ["a"]
    assert (tmp_path / "current").resolve() == first.resolve()
    second = write_bundle(tmp_path, rig, good, name="a")  # a name clash gets a suffix
    assert second.name == "a-2" and (tmp_path / "current").resolve() == second.resolve()


def test_smoother_reduces_tracker_noise():
    rng = np.random.default_rng(3)
    t = np.arange(600) / 60.0
    truth = np.column_stack([50 * np.cos(0.5 * t), 50 * np.sin(0.5 * t), 190 + 0 * t])
    noisy = truth + rng.normal(0, 0.25, truth.shape)
    sm = smooth_track(t, noisy, 0.25)
    raw = np.sqrt(np.mean(np.sum((noisy - truth) ** 2, axis=1)))
    smooth = np.sqrt(np.mean(np.sum((sm - truth) ** 2, axis=1)))
    assert smooth < 0.5 * raw, (smooth, raw)


def test_collection_plan_keeps_inside_the_rate_limit():
    rig = load_rig()
    zero = np.full(4, 0.2)
    cycle = 1.0 / rig.loop.rate_hz
    fast = plan(rig, zero, CollectionConfig(total=200, sample_period_s=0.004), cycle)
    limit = 0.8 * min(rig.safety.tendon_rate_mm_s, rig.drives.max_velocity_mm_s) * cycle
    from calibration.collect import _dense

    for pts, tps in fast:
        q = module_targets(zero, _dense(pts, tps), rig.robot.length_mm,
                           rig.robot.tendon_radius_mm)
        assert np.max(np.abs(np.diff(q, axis=0))) <= limit + 1e-12
    assert max(t for _, t in fast) > 1  # the big circles had to slow down
    with pytest.raises(Exception, match="workspace"):
        plan(rig, zero, CollectionConfig(total=200, diameters_mm=(300.0,)), cycle)


def test_calibrate_measures_the_tracker_latency_and_runs_with_it(calibrated):
    """The sweep's latency lands between the hidden shortest latency and its jitter plus the
    reply pipeline and the filter's own lag on a circle (a few ms): the rig file's 14 ms is
    not what it reports, and the bundle's summary says the measured value is the one used."""
    rig = calibrated["rig"]
    bundle = load_bundle(calibrated["out"], rig)
    lat = bundle.calibration.registration.extra["tracker_latency"]
    hidden = rig.plant.tracker
    assert hidden.latency_s < lat["latency_s"] < hidden.latency_s + hidden.latency_jitter_s \
        + 0.008, lat
    assert lat["frames_used"] > 100, lat
    summary = json.loads((bundle.path / "summary.json").read_text())
    assert summary["tracker_latency_used_s"] == pytest.approx(lat["latency_s"])
