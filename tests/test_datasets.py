"""Datasets: six circles and the CC pretraining set, recording path, on-disk format."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from calibration.train import cc_pretraining_set
from controller.kinematics import cable_lengths_from_tip, tip_from_cable_lengths
from controller.records.dataset import Dataset, DatasetError, random_split
from controller.trajectories import SIX_CIRCLE_SAMPLES, six_circle_counts
from simulator.datasets import CCPlant, record_trajectories, six_circles


@pytest.fixture(scope="module")
def cc_six(rig):
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    plant = CCPlant(s, D, zero_mm=(0.3, -0.2, 0.1, 0.4))
    return six_circles(plant, rig, seed=3), plant


def test_six_circles_size_split_and_groups(cc_six):
    ds, _ = cc_six
    assert len(ds) == SIX_CIRCLE_SAMPLES
    assert ds.train.sum() == round(0.8 * SIX_CIRCLE_SAMPLES)
    counts = np.bincount(ds.group)
    assert counts.tolist() == six_circle_counts()
    assert counts.sum() == SIX_CIRCLE_SAMPLES
    # samples per circle grow with the diameter (constant tip speed)
    assert np.all(np.diff(counts) > 0)
    radii = [np.hypot(*ds.desired_mm[ds.group == g].T).mean() for g in range(6)]
    np.testing.assert_allclose(radii, [18, 36, 54, 72, 90, 108], atol=1e-6)


def test_recording_path_encoder_and_tracker(cc_six, rig):
    ds, plant = cc_six
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    cpm = rig.drives.counts_per_mm
    counts = ds.module_mm * cpm
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)  # whole encoder counts
    np.testing.assert_allclose(ds.lengths_mm, s - (ds.module_mm - plant.zero_mm), atol=1e-12)
    # tracker noise: the CC stand-in's true tip is known
    truth = tip_from_cable_lengths(ds.lengths_mm, s, D)
    resid = ds.tip_mm - truth
    assert np.std(resid) == pytest.approx(rig.plant.tracker.noise_mm, rel=0.05)
    assert np.abs(resid.mean(axis=0)).max() < 0.03
    # commanded by the CC inverse: the CC plant lands on the desired tip up to quantisation
    np.testing.assert_allclose(truth[:, :2], ds.desired_mm, atol=1e-3)


def test_save_load_round_trip_plain_numpy(cc_six, tmp_path):
    ds, _ = cc_six
    path = ds.save(tmp_path / "six.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["six.npz"]  # no temp file left
    with np.load(path, allow_pickle=False) as z:  # a user opens it with numpy alone
        assert z["tip_mm"].shape == (SIX_CIRCLE_SAMPLES, 3)
        meta = json.loads(str(z["meta"]))
    assert meta["s_mm"] == ds.meta["s_mm"] and meta["version"] == 1
    back = Dataset.load(path)
    for key in ("tip_mm", "lengths_mm", "module_mm", "desired_mm", "group", "train"):
        np.testing.assert_array_equal(getattr(back, key), getattr(ds, key))
    tr, te = back.split()
    assert len(tr) + len(te) == len(ds) and tr.train.all() and not te.train.any()


def test_load_refuses_bad_files(tmp_path, rig):
    bad = tmp_path / "bad.npz"
    np.savez(bad, tip_mm=np.zeros((3, 3)))
    with pytest.raises(DatasetError, match="lacks"):
        Dataset.load(bad)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(DatasetError, match="cannot read"):
        Dataset.load(junk)
    ds = cc_pretraining_set(rig, n=10)
    ds.meta["s_mm"] = 150.0
    with pytest.raises(DatasetError, match="s_mm"):
        ds.check_rig(rig)


def test_dataset_validates_arrays():
    with pytest.raises(DatasetError, match="lengths_mm has shape"):
        Dataset(np.zeros((2, 3)), np.ones((2, 3)), np.zeros((2, 4)), np.zeros((2, 2)),
                np.zeros(2), np.ones(2, bool))
    with pytest.raises(DatasetError, match="NaN"):
        Dataset(np.full((1, 3), np.nan), np.ones((1, 4)), np.zeros((1, 4)), np.zeros((1, 2)),
                np.zeros(1), np.ones(1, bool))


def test_path_outside_workspace_refused(rig):
    plant = CCPlant(rig.robot.length_mm, rig.robot.tendon_radius_mm)
    with pytest.raises(DatasetError, match="workspace"):
        record_trajectories(plant, rig, [np.array([[10.0, 0.0], [200.0, 0.0]])])
    far = CCPlant(rig.robot.length_mm, rig.robot.tendon_radius_mm, zero_mm=(24.0,) * 4)
    with pytest.raises(DatasetError, match="drive limits"):
        record_trajectories(far, rig, [np.array([[100.0, 0.0]])])


def test_cc_pretraining_set_is_exact_cc(rig):
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    ds = cc_pretraining_set(rig, n=100, seed=2)
    assert len(ds) == 100 and ds.train.all()
    assert np.hypot(ds.tip_mm[:, 0], ds.tip_mm[:, 1]).max() <= 108.0 + 1e-6
    eq7 = cable_lengths_from_tip(ds.tip_mm[:, 0], ds.tip_mm[:, 1], s, D, exact=True)
    np.testing.assert_allclose(ds.lengths_mm, eq7, atol=1e-6)
    other = cc_pretraining_set(rig, n=100, seed=3)
    assert not np.allclose(other.tip_mm, ds.tip_mm)


def test_cc_pretraining_disk_scales_with_the_robot_length(rig):
    """The disk keeps the 200 mm robot's bend on any length: a 150 mm robot (where 108 mm
    would exceed the 0.7 s limit) gets a 81 mm disk, a 300 mm one 162 mm."""
    for s, r_max in ((150.0, 81.0), (300.0, 162.0)):
        short = rig.replace(robot=dataclasses.replace(
            rig.robot, length_mm=s, disk_count=int(s / 15.0), disk_spacing_mm=15.0))
        ds = cc_pretraining_set(short, n=400, seed=1)
        r = np.hypot(ds.tip_mm[:, 0], ds.tip_mm[:, 1])
        assert r.max() <= r_max + 1e-6 and r.max() > 0.9 * r_max
    assert cc_pretraining_set(rig, n=5, seed=0).meta["max_radius_mm"] == 108.0


def test_random_split_is_seeded():
    a, b = random_split(100, 0.8, 1), random_split(100, 0.8, 1)
    assert a.sum() == 80 and np.array_equal(a, b)
    assert not np.array_equal(a, random_split(100, 0.8, 2))
    with pytest.raises(DatasetError, match="train_fraction"):
        random_split(10, 1.5)


def test_records_from_the_simulator_plant(rig):
    plant_mod = pytest.importorskip("simulator.plant")
    plant = plant_mod.Plant(rig)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    path = 50.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    ds = record_trajectories(plant, rig, [path], seed=0)
    assert len(ds) == 12
    assert ds.meta["plant"] == "simulator.plant.Plant"
    counts = ds.module_mm * rig.drives.counts_per_mm
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    # gravity, stretch and friction move the real tip off the CC prediction, but it still
    # bends towards the commanded direction, by a commanded-like amount
    ang_err = np.angle(np.exp(1j * (np.arctan2(ds.tip_mm[:, 1], ds.tip_mm[:, 0]) - ang)))
    assert np.max(np.abs(ang_err)) < 0.3
    r = np.hypot(ds.tip_mm[:, 0], ds.tip_mm[:, 1])
    assert np.all((r > 0.3 * 50.0) & (r < 1.2 * 50.0))
    assert np.all(np.linalg.norm(ds.tip_mm - ds.tip_mm.mean(axis=0), axis=1) > 0.1)
    # through the tracker model: noise-free, it maps back to the plant's own tip exactly ...
    clean_plant = plant_mod.Plant(rig)
    clean = record_trajectories(clean_plant, rig, [path], seed=0, noise_mm=0.0)
    assert clean.meta["tracker"] == "simulator.tracker_model"
    np.testing.assert_allclose(clean.tip_mm[-1], clean_plant.state.tip_mm, atol=1e-6)
    # ... and with noise it differs by about noise_mm per axis (same deterministic plant)
    resid = ds.tip_mm - clean.tip_mm
    assert 0.4 * rig.plant.tracker.noise_mm < np.std(resid) < 2.0 * rig.plant.tracker.noise_mm
