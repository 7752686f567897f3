"""``tdcr calibrate``: from a freshly assembled rig to a calibration bundle, in one command.

    tdcr calibrate [--rig PATH] [--bus URL] [--tracker-port P] [--lockstep] [--out DIR]
                   [--skip-collection] [--train {none,pretrain,full}] [--samples N]

Order: drives brought up, tracker started; pre-flight; tendon zeroing and pretension;
tracker-to-base registration (refused over ``calibration.registration_max_rms_mm``); the six
data circles (``calibration.collect``, RTS-smoothed tracker); the CC pretraining of CCMINN (one
epoch on 100 CC samples) while the drives hold; then the robot returns to its zero and the drives
are shut down, so that the optional full offline training (CCMINN on the collected data, and the
learned forward models) costs no robot time; last the bundle (``calibration.bundle``) is written
atomically under ``--out`` (default ``calibrations``) and made ``current``.

The drives keep getting SYNC and the master heartbeat during every computation while enabled
(``RigIO.run_while_holding``). SIGINT / SIGTERM: the robot ramps to its zero (or holds where it
is when no zero is known yet), the drives shut down, and no bundle is written; the previous
bundle stays ``current``. Exit codes: 0 done, 1 failed, 2 bad input, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.collect import DEFAULT_SAMPLE_PERIOD_S, CollectionConfig
from calibration.latency import with_measured_latency
from calibration.registration import CIRCLE_BEND_RAD, axial_note, axial_tip_error
from calibration.rig_io import RigIO
from controller.records.dataset import Dataset
from controller.rig_config import RigConfig, default_rig_path, load_rig
from controller.trajectories import SIX_CIRCLE_SAMPLES

__all__ = ["CalibrateOptions", "CalibrationInterrupted", "calibrate", "main"]

log = logging.getLogger("tdcr.calibrate")

TRAIN_MODES = ("none", "pretrain", "full")
DEFAULT_EPOCHS = 100  # full offline training (the paper's CCMINN is at 0.5 % after 43)
FORWARD_MLP_EPOCHS = 100


class CalibrationInterrupted(RuntimeError):
    """SIGINT / SIGTERM arrived: the robot was stopped and no bundle written."""


@dataclass
class CalibrateOptions:
    """What ``tdcr calibrate`` was asked to do (see the module docstring)."""

    rig: RigConfig
    rig_path: Path
    out: Path = Path("calibrations")
    bus: str | None = None
    tracker_port: str | None = None
    lockstep: bool = False
    skip_collection: bool = False
    train: str = "pretrain"
    samples: int = SIX_CIRCLE_SAMPLES
    sample_period_s: float = DEFAULT_SAMPLE_PERIOD_S
    epochs: int = DEFAULT_EPOCHS
    seed: int = 0
    progress: bool = True
    bundle_name: str | None = None

    def __post_init__(self) -> None:
        if self.train not in TRAIN_MODES:
            raise ValueError(f"train = {self.train!r}: choose one of {', '.join(TRAIN_MODES)}")
        if self.train == "full" and self.skip_collection:
            raise ValueError("--train full needs the collected data: drop --skip-collection")
        if self.epochs < 1:
            raise ValueError(f"epochs = {self.epochs}: must be >= 1")


class _StoppableIO(RigIO):
    """RigIO whose ticks raise CalibrationInterrupted once ``stop`` is set (unless stopping)."""

    def __init__(self, *a: Any, stop: threading.Event, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.stop = stop
        self.stopping = False

    def tick(self, targets_mm: Any = None) -> None:
        if self.stop.is_set() and not self.stopping:
            raise CalibrationInterrupted("calibration interrupted")
        super().tick(targets_mm)


@dataclass
class _State:
    phases: dict[str, float] = field(default_factory=dict)
    zero: Any = None


def _phase(st: _State, io: RigIO, name: str, t0: int) -> None:
    st.phases[name] = (io.ticks - t0) * io.cycle_s


class _Progress:
    """A rich progress bar over the collection with the robot time left and the wall ETA."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._p: Any = None
        self._task: Any = None

    def __enter__(self) -> _Progress:
        if self.enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self._p = Progress(TextColumn("collecting"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("robot time left {task.fields[left]}"),
                               TextColumn("wall"), TimeRemainingColumn(), transient=True)
            self._p.__enter__()
            self._task = self._p.add_task("collect", total=None, left="?")
        return self

    def __call__(self, done: int, total: int, robot_left_s: float) -> None:
        if self._p is not None:
            m, s = divmod(round(robot_left_s), 60)
            self._p.update(self._task, completed=done, total=total, left=f"{m}:{s:02d}")

    def __exit__(self, *exc: object) -> None:
        if self._p is not None:
            self._p.__exit__(None, None, None)


def _pretrain(rig: RigConfig, seed: int):
    from calibration.train import pretrain_de_novo

    return pretrain_de_novo(rig, seed)


def _full_training(model: Any, ds: Dataset, epochs: int, seed: int, progress: bool
                   ) -> dict[str, Any]:
    from calibration.train import TrainConfig, train

    tr, te = ds.split()
    hist = train(model, tr, te, TrainConfig(epochs=epochs, seed=seed), progress=progress,
                 label=model.model_name)
    return {"train_loss": list(hist.train_loss), "test_loss": list(hist.test_loss),
            "epochs": epochs}


def _forward_models(rig: RigConfig, ds: Dataset, seed: int) -> dict[str, Any]:
    from controller.models.fkm import CCForward, MLPForward, grid_search_rbf, mean_errors

    s = rig.robot.length_mm
    tr, te = ds.split()
    n_val = max(1, len(tr) // 5)
    fit_l, fit_t = tr.lengths_mm[n_val:], tr.tip_mm[n_val:]
    val = (tr.lengths_mm[:n_val], tr.tip_mm[:n_val])
    out: dict[str, Any] = {}
    cc = CCForward(s, rig.robot.tendon_radius_mm)
    out["cc"] = {"euclid_mm": mean_errors(cc.predict(te.lengths_mm), te.tip_mm)["euclid"],
                 "settings": "constant curvature"}
    # k-means needs fewer centres than samples (a shortened collection has few)
    centres = tuple(c for c in (20, 40, 80, 160) if c <= len(fit_l) // 2) or (
        max(2, len(fit_l) // 4),)
    g = grid_search_rbf(s, (fit_l, fit_t), val, centres=centres, widths=(0.35, 0.5, 1.0),
                        seed=seed)
    out["rbf"] = {"euclid_mm": mean_errors(g.model.predict(te.lengths_mm), te.tip_mm)["euclid"],
                  "settings": f"{int(g.best['n_centres'])} centres, sigma {g.best['sigma']:g}"}
    mlp = MLPForward(s, 16, epochs=FORWARD_MLP_EPOCHS, seed=seed).fit(fit_l, fit_t)
    out["mlp"] = {"euclid_mm": mean_errors(mlp.predict(te.lengths_mm), te.tip_mm)["euclid"],
                  "settings": f"hidden 16, {FORWARD_MLP_EPOCHS} epochs"}
    return out


def zero_and_register(io: RigIO, rig: RigConfig):
    """Tendon zeroing, then the registration sweep, with the rig's ``[calibration]`` settings;
    returns (ZeroingResult, Registration). The drives keep ticking throughout."""
    from calibration.pose_sweep import register
    from calibration.zeroing import zero_tendons

    c = rig.calibration
    zero = zero_tendons(io, pretension_mm=c.pretension_mm, release_mm=c.release_mm,
                        rise_ma=c.zero_rise_ma, max_travel_mm=c.zero_max_travel_mm,
                        speed_mm_s=c.move_speed_mm_s)
    reg = register(io, rig, zero.zero_mm, max_residual_mm=c.registration_max_rms_mm,
                   bend_rad=c.registration_bend_rad, directions=c.registration_directions)
    return zero, reg


def calibrate(opts: CalibrateOptions, stop: threading.Event | None = None) -> dict[str, Any]:
    """Run the routine and write the bundle; returns the summary (also ``summary.json``).

    ``stop``: set it (signal handler) to stop the robot safely and write no bundle; the call
    then raises CalibrationInterrupted.
    """
    from calibration.bundle import write_bundle
    from calibration.collect import collect_six_circles, to_dataset
    from calibration.preflight import run_preflight
    from calibration.result import CalibrationResult
    from firmware_bridge.epos4 import Epos4Drives
    from firmware_bridge.ndi.client import connect_from_rig
    from firmware_bridge.transport import open_bus_from_rig, open_bus_from_url

    rig = opts.rig
    c = rig.calibration
    stop = stop or threading.Event()
    rig_text = opts.rig_path.read_bytes()
    st = _State()
    wall0 = time.monotonic()
    if not opts.lockstep:  # as tdcr run does in real time (controller.loop.realtime)
        from controller.loop.realtime import helper_priority, prepare_process

        helper_priority()  # this thread ticks; it and the threads it starts: SCHED_FIFO 30
        prepare_process()  # no full collection (GIL held 0.2 s) once the drives are enabled
    bus = (open_bus_from_url(opts.bus, rig.bus.bitrate) if opts.bus
           else open_bus_from_rig(rig.bus))
    drives = client = io = None
    ds = model = None
    pre_loss = math.nan
    try:
        drives = Epos4Drives(bus, rig, lockstep=opts.lockstep)
        drives.bring_up()
        client, tools = connect_from_rig(rig, port=opts.tracker_port)
        if tools.reference is not None:
            log.info("the tip is measured relative to the reference tool on the robot's base "
                     "(port handle %#04x; tip %#04x): the registration maps its frame",
                     tools.reference, tools.tip)
        io = _StoppableIO(drives, client, rig, lockstep=opts.lockstep, tools=tools, stop=stop)
        t0 = io.ticks
        pre = run_preflight(io)
        pre.raise_if_failed()
        _phase(st, io, "preflight", t0)
        zero, reg = zero_and_register(io, rig)
        rig_measured, latency_note = with_measured_latency(rig, reg)
        log.info("%s", latency_note)
        st.zero = np.asarray(zero.zero_mm)
        st.phases["zeroing"] = zero.duration_s
        st.phases["registration"] = reg.duration_s
        log.info("registration residual %.3f mm; marker offset along the tip axis %s",
                 reg.residual_rms_mm, axial_note(reg.marker_offset_mm[2]))
        cfg = CollectionConfig(total=opts.samples, sample_period_s=opts.sample_period_s,
                               move_speed_mm_s=c.move_speed_mm_s, seed=opts.seed)
        if not opts.skip_collection:
            t0 = io.ticks
            log.info("collecting %d samples on %d circles", cfg.total, len(cfg.diameters_mm))
            with _Progress(opts.progress) as bar:
                raw = collect_six_circles(io, rig, zero.zero_mm, cfg, progress=bar)
            ds = io.run_while_holding(lambda: to_dataset(raw, rig_measured, reg, io.cycle_s, cfg))
            _phase(st, io, "collection", t0)
        if opts.train != "none":
            t0 = io.ticks
            model, pre_loss = io.run_while_holding(lambda: _pretrain(rig, opts.seed))
            _phase(st, io, "pretraining", t0)
        io.move_to(zero.zero_mm, c.move_speed_mm_s)
        robot_s = io.robot_time_s
    except CalibrationInterrupted:
        if io is not None:
            io.stopping = True
            try:
                if st.zero is not None:
                    io.move_to(st.zero, min(c.move_speed_mm_s, io.max_speed_mm_s))
                else:
                    io.hold(0.1)
                log.warning("stop: %s; shutting the drives down; no bundle written",
                            "ramped to the zero" if st.zero is not None else "held in place")
            except Exception as exc:  # the stop must still reach shutdown
                log.warning("stop ramp: %s", exc)
        raise
    finally:
        if client is not None:
            client.close()
        if drives is not None:
            try:
                drives.shutdown()
            except Exception as exc:  # already in the safe state, or the bus is gone
                log.debug("shutdown: %s", exc)
            drives.stop_heartbeat()
        bus.shutdown()
        if not opts.lockstep:
            from controller.loop.realtime import normal_priority

            normal_priority()  # the drives are off: training and the bundle need no priority
    if stop.is_set():
        raise CalibrationInterrupted("calibration interrupted")
    training: dict[str, Any] | None = None
    forward = None
    if model is not None:
        training = {"mode": opts.train, "model": model.model_name, "pretrain_mape_pct": pre_loss}
        if opts.train == "full" and ds is not None:
            training.update(_full_training(model, ds, opts.epochs, opts.seed, opts.progress))
            forward = _forward_models(rig, ds, opts.seed)
    calib = CalibrationResult.of(rig, zero, reg)
    summary = {"rig": rig.name, "robot_time_s": robot_s, "phases_s": st.phases,
               "wall_s": time.monotonic() - wall0, "lockstep": opts.lockstep,
               "registration_residual_rms_mm": reg.residual_rms_mm,
               "registration_frame": calib.frame,
               "marker_axial_mm": reg.marker_offset_mm[2],
               "marker_axial": "given (rig file tracker.marker_offset_mm[2]); not observable",
               "tip_error_per_axial_mm_at_0.62_rad": axial_tip_error(1.0, CIRCLE_BEND_RAD)[0],
               "tracker_latency": reg.extra.get("tracker_latency"),
               "tracker_latency_used_s": float(rig_measured.tracker.latency_s),
               "zero_mm": list(zero.zero_mm), "samples": len(ds) if ds is not None else 0,
               "train": opts.train, "training": training, "forward_models": forward}

    def build(tmp: Path) -> None:
        from calibration.report import write_report
        from controller.models.weights import save_weights
        from controller.records.atomic_io import atomic_write_bytes, atomic_write_json

        atomic_write_bytes(tmp / "rig.toml", rig_text)
        calib.save(tmp / "calibration.json")
        atomic_write_json(tmp / "zeroing.json", zero.to_dict())
        atomic_write_json(tmp / "registration.json", reg.to_dict())
        atomic_write_json(tmp / "preflight.json", pre.to_dict())
        if ds is not None:
            ds.save(tmp / "dataset.npz")
        if model is not None:
            save_weights(tmp / "weights.safetensors", model, extra={
                "source": f"tdcr calibrate --train {opts.train}",
                "pretrain_mape_pct": f"{pre_loss:.5f}"})
        write_report(tmp, rig_name=rig.name, zero=zero, reg=reg,
                     limit_mm=c.registration_max_rms_mm, dataset=ds, training=training,
                     forward=forward, durations={**st.phases, "total": robot_s},
                     frame=calib.frame)
        atomic_write_json(tmp / "summary.json", _json_safe(summary))

    if stop.is_set():  # during the offline training: still no bundle
        raise CalibrationInterrupted("calibration interrupted")
    path = write_bundle(opts.out, rig, build, name=opts.bundle_name,
                        info={"robot_time_s": robot_s, "train": opts.train})
    summary["bundle"] = str(path)
    return summary


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr calibrate``."""
    p = argparse.ArgumentParser("tdcr calibrate", description=__doc__.splitlines()[0])
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--bus", help="bus URL, overriding the rig file (e.g. from tdcr sim)")
    p.add_argument("--tracker-port", help="tracker serial port or tcp://HOST:PORT (a Vega), "
                   "overriding the rig file")
    p.add_argument("--lockstep", action="store_true",
                   help="the bus is a tdcr sim --lockstep: each SYNC is one cycle")
    p.add_argument("--out", type=Path, default=Path("calibrations"),
                   help="bundle root: bundles/<time>/ and the 'current' link (default "
                        "calibrations)")
    p.add_argument("--skip-collection", action="store_true",
                   help="zeroing and registration only (no dataset)")
    p.add_argument("--train", choices=TRAIN_MODES, default="pretrain",
                   help="none | pretrain (one epoch on 100 CC samples, default) | full "
                        "(pretraining, then offline training on the data + forward models)")
    p.add_argument("--samples", type=int, default=SIX_CIRCLE_SAMPLES,
                   help=f"samples over the six circles (default {SIX_CIRCLE_SAMPLES})")
    p.add_argument("--sample-period-s", type=float, default=DEFAULT_SAMPLE_PERIOD_S,
                   help="robot time between samples along a circle (default "
                        f"{DEFAULT_SAMPLE_PERIOD_S:g} s)")
    p.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS,
                   help=f"epochs of full training (default {DEFAULT_EPOCHS})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    rig_path = Path(args.rig) if args.rig else default_rig_path()
    rig = load_rig(rig_path)
    try:
        opts = CalibrateOptions(rig=rig, rig_path=rig_path, out=args.out, bus=args.bus,
                                tracker_port=args.tracker_port, lockstep=args.lockstep,
                                skip_collection=args.skip_collection, train=args.train,
                                samples=args.samples, sample_period_s=args.sample_period_s,
                                epochs=args.epochs, seed=args.seed,
                                progress=not args.no_progress and sys.stdout.isatty())
    except ValueError as exc:
        print(f"tdcr calibrate: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.warning("%s: stopping the robot", signal.Signals(signum).name)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = calibrate(opts, stop)
    except CalibrationInterrupted:
        print("tdcr calibrate: interrupted; robot stopped, no bundle written (the previous one "
              "stays current)", file=sys.stderr)
        return 130
    except Exception as exc:  # every routine's error names its cause
        print(f"tdcr calibrate: failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print(json.dumps({k: summary[k] for k in ("bundle", "robot_time_s", "samples",
                                              "registration_residual_rms_mm")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
