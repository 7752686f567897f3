"""Will it work on my robot? The whole learning session on a seeded family of plants.

    python -m benchmarks.robustness --json PATH [--plants 12] [--seed 0] [--jobs 2] [--out DIR]
                                    [--base-tilt-deg DEG] [--model ccminn|ccminn-pull]

Each plant is a robot of another length, built with other errors, with another tracker and
payload, drawn from :data:`RANGES` (seeded: plant i of seed S is the same whatever ``--plants``
says). Per plant, through the real stack, with the shipped controller settings untouched:

1. two rig files from the shipped one: ``plant.toml`` (the simulator's: ``[robot]`` as drawn
   and the sampled ``[plant]``, unloaded) and ``rig.toml`` (the controller's: the same
   ``[robot]``, every other section the shipped one, and no ``[plant]`` section at all, so
   the controller, the learner and the calibration cannot see the hidden truth);
2. ``tdcr calibrate --lockstep --skip-collection --train none`` (tendon zeroing and the
   registration, as the experiment suite calibrates) against ``tdcr sim --lockstep`` of the
   unloaded plant: a bundle;
3. one learning session (``tdcr.experiments.sessions.run_session``: ``tdcr sim
   --lockstep`` of the plant with its payload hung, ``plant.payload_g`` through ``--set``, and
   a truth log; ``tdcr run`` with the bundle's calibration): the experiment suite's free-space
   CCMINN session (de novo start, learning until a loop is below the threshold, then one
   open-loop loop; at most 10 loops of 10 s), on a circle scaled with the drawn length
   (diameter 120 mm x L / 200 mm: the default's bend on every robot, so the tendons travel as
   far as on the default robot), no ``tdcr run --set`` (the suite's clamp included: the shipped
   ``safety.out_of_travel = "hold"``);
4. after the run, reporting only, the truth log joined with the run log (``join_truth``) and
   the calibration compared with the plant (``tdcr.sim_check.truth_errors``).

Plant ranges (:data:`RANGES`; per tendon: four independent draws):

===============================  ==============  ===========================================
true backbone length             150 - 300 mm    ``[robot] length_mm`` is the drawing's, off by
                                                 up to 2 %: ``plant.length_error_mm`` = true -
                                                 drawn; ``disk_count`` = round(drawn / 20 mm),
                                                 ``disk_spacing_mm`` = drawn / count
drawn length off the true one    -2 - +2 %       of the true length
tendon hole radius               -5 - +5 %       of ``robot.tendon_radius_mm`` (8 mm, kept at
                                                 the drawing's): ``plant.tendon_radius_error_mm``
tendon hole angle                -3 - +3 deg     ``plant.tendon_angle_error_deg``
backbone diameter                1.125-1.875 mm  1.5 mm +- 25 %
backbone modulus                 40 - 75 GPa     NiTi
tendon-hole friction             0.05 - 0.25     ``plant.friction_coeff``
tendon slack                     0 - 3 mm        ``plant.tendon_slack_mm``
tracker noise along its axis     0.1 - 0.4 mm    ``plant.tracker.noise_axial_mm`` (RMS, white);
                                                 the controller's ``loop.measurement_noise_mm``
                                                 stays 0.25 (the datasheet's)
depth / lateral noise ratio      2 - 3           ``plant.tracker.noise_mm`` (across the axis) =
                                                 the axial noise / this
tracker latency                  10 - 30 ms      ``plant.tracker.latency_s``; the controller's
                                                 ``tracker.latency_s`` stays 14 ms
payload                          0 - 100 g       hung after calibration, hanging mode
===============================  ==============  ===========================================

The disks' spacing spread, sheath exit offsets, base tilt, tracker placement and marker
offset stay the shipped rig's; ``geometry_seed`` and ``tracker.seed`` are drawn per plant.
``--base-tilt-deg DEG`` puts every base DEG from level instead (in the shipped tilt's
direction): what a lab that levelled its base gets (docs/robustness.md, "A levelled base").

Per plant in the JSON (``plants``): its parameters, ``completed`` (calibrated, and the
session's ``summary.json`` says "run complete") with ``reason`` when not, ``mvdpe_mm`` (the
tracker's MVDPE after learning: the open-loop loop's, the suite's ``mvdpe_mm``; a session
that never reached application mode: its last learning loop's, ``mvdpe_loop`` says which),
``true_mvdpe_mm`` and ``true_maxvdpe_mm`` (the same loop on the simulator's true tip),
``lmvdpe_mm`` / ``true_lmvdpe_mm`` (the last learning loop), ``loops_to_threshold`` (the first
learning loop whose tracker RMVDPE, in % of the drawn length, is below ``learning.threshold_pct``
(1 %), of the loops the excitation left alone, as the suite counts it; null if none),
``safety_events`` (the stop when it was not "run complete", the safety filter's clamps and
holds, learner restarts, gated tracker frames), ``calibration`` (registration residual, robot
time, and its errors against the truth) and ``wall_s``. A plant that fails is recorded with
its reason, never dropped. Top level: ``completed``, ``total``, ``true_mvdpe_mm``
(``median``, ``worst``, ``n``), ``loops_to_threshold_worst``, ``goals`` (each with
``measured`` and ``met``; a goal over every plant is missed when a plant has no figure),
``ranges``, ``notes``, ``wall_s``, ``machine``. ``--out`` keeps each plant's rig files,
calibration bundle and run folder (default: a new temporary folder, printed).
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from benchmarks.report import atomic_write_json, machine_info, parser, print_rows, write_json
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.rig_config import PlantParams, default_rig_path, load_rig

__all__ = ["GOALS", "RANGES", "PlantSample", "Range", "calibrate_plant", "main",
           "plant_record", "plant_session", "print_goals", "print_plants", "rig_toml", "run",
           "run_plant", "safety_events", "sample_plants", "skipped_notes", "summarize",
           "write_rigs"]

DEFAULT_LENGTH_MM = 200.0  # the shipped robot's, on which the default circle is 120 mm
DEFAULT_DIAMETER_MM = 120.0
DISK_SPACING_MM = 20.0  # the spacing disk_count is chosen to keep
SESSION_LOOPS = 10  # the experiment suite's learning session (SuiteOptions.max_loops)
LOOP_PERIOD_S = 10.0  # and its loop period
CALIBRATE_TIMEOUT_S = 900.0


@dataclass(frozen=True)
class Range:
    """One sampled quantity: uniform in [lo, hi] (``unit``), four draws when ``per_tendon``.

    ``key``: the ``[plant]`` field it sets (``plant.friction_coeff``), or a derived quantity
    (``length_mm``, ``length_error_pct``, ``tendon_radius_error_pct``, ``payload_g``) that
    :func:`sample_plants` turns into rig values."""

    key: str
    lo: float
    hi: float
    unit: str
    per_tendon: bool = False
    doc: str = ""


#: the plant family; draws are made in this order, every one of them even when the config
#: lacks its field (so a field added later does not change the other draws)
RANGES: tuple[Range, ...] = (
    Range("length_mm", 150.0, 300.0, "mm", doc="true backbone length"),
    Range("length_error_pct", -2.0, 2.0, "%", doc="drawn length - true, % of the true"),
    Range("tendon_radius_error_pct", -5.0, 5.0, "%", True,
          doc="hole radius off robot.tendon_radius_mm -> plant.tendon_radius_error_mm"),
    Range("plant.tendon_angle_error_deg", -3.0, 3.0, "deg", True),
    Range("plant.backbone_diameter_mm", 1.125, 1.875, "mm", doc="1.5 mm +- 25 %"),
    Range("plant.backbone_modulus_gpa", 40.0, 75.0, "GPa"),
    Range("plant.friction_coeff", 0.05, 0.25, ""),
    Range("plant.tendon_slack_mm", 0.0, 3.0, "mm", True),
    Range("plant.tracker.noise_axial_mm", 0.1, 0.4, "mm",
          doc="white noise along the camera's viewing axis (RMS)"),
    Range("tracker_depth_ratio", 2.0, 3.0, "",
          doc="along / across the viewing axis -> plant.tracker.noise_mm (across)"),
    Range("plant.tracker.latency_s", 0.010, 0.030, "s"),
    Range("payload_g", 0.0, 100.0, "g", doc="hung after calibration (tdcr sim --set)"),
)

#: the goals (issue 17): figure -> (limit, what it is over)
GOALS: dict[str, float] = {
    "true_mvdpe_median_mm": 0.6,
    "true_mvdpe_worst_mm": 1.0,
    "loops_to_threshold_worst": 5,
}


def _has_field(cls: type, path: Sequence[str]) -> bool:
    """True when the dataclass ``cls`` has the (nested) field ``path``."""
    for i, name in enumerate(path):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if name not in fields:
            return False
        if i < len(path) - 1:
            nxt = fields[name].default_factory  # type: ignore[misc]
            if nxt is dataclasses.MISSING or not dataclasses.is_dataclass(nxt):
                return False
            cls = nxt  # type: ignore[assignment]
    return True


def _set(tree: dict[str, Any], path: Sequence[str], value: Any) -> None:
    for name in path[:-1]:
        tree = tree.setdefault(name, {})
    tree[path[-1]] = value


@dataclass(frozen=True)
class PlantSample:
    """One plant of the family: what its two rig files hold beyond the shipped rig.

    ``robot``: the ``[robot]`` values (the drawing's); ``plant``: the nested ``[plant]`` values
    (unloaded); ``payload_g``: hung for the session only; ``drawn``: every draw by its
    :data:`RANGES` key (a list per tendon); ``skipped``: sampled fields the config lacks."""

    index: int
    seed: int
    true_length_mm: float
    robot: dict[str, Any]
    plant: dict[str, Any]
    payload_g: float
    drawn: dict[str, Any]
    skipped: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        return f"plant-{self.index:02d}"

    @property
    def circle_diameter_mm(self) -> float:
        """The session's circle: the default's bend on this robot (scaled by the drawn
        length, what the user knows)."""
        return DEFAULT_DIAMETER_MM * self.robot["length_mm"] / DEFAULT_LENGTH_MM

    def params(self) -> dict[str, Any]:
        """The plant's parameters for the report (mm, deg, GPa, s, g)."""
        p = self.plant
        tr = p.get("tracker", {})
        return {"true_length_mm": self.true_length_mm,
                "drawn_length_mm": self.robot["length_mm"],
                "length_error_mm": p["length_error_mm"],
                "disk_count": self.robot["disk_count"],
                "disk_spacing_mm": self.robot["disk_spacing_mm"],
                "tendon_radius_error_mm": p["tendon_radius_error_mm"],
                "tendon_angle_error_deg": p.get("tendon_angle_error_deg"),
                "backbone_diameter_mm": p.get("backbone_diameter_mm"),
                "backbone_modulus_gpa": p.get("backbone_modulus_gpa"),
                "friction_coeff": p.get("friction_coeff"),
                "tendon_slack_mm": p.get("tendon_slack_mm"),
                "tracker_noise_mm": tr.get("noise_mm"),
                "tracker_noise_axial_mm": tr.get("noise_axial_mm"),
                "tracker_latency_s": tr.get("latency_s"),
                "payload_g": self.payload_g,
                "base_tilt_deg": list(p.get("base_tilt_deg", load_rig().plant.base_tilt_deg)),
                "geometry_seed": p["geometry_seed"], "tracker_seed": tr["seed"],
                "circle_diameter_mm": self.circle_diameter_mm}


def levelled_tilt_deg(tilt_deg: float) -> tuple[float, float]:
    """``plant.base_tilt_deg`` (about x, y of B) for a base ``tilt_deg`` from level in the
    shipped rig's direction (0.4, -0.3 deg: 0.5 deg; x when the shipped base is level)."""
    if not 0.0 <= tilt_deg <= 10.0:  # (NaN too)
        raise ValueError(f"base tilt {tilt_deg!r} deg: must be in [0, 10]")
    tx, ty = load_rig().plant.base_tilt_deg
    norm = math.hypot(tx, ty)
    if norm == 0.0:
        return float(tilt_deg), 0.0
    return tx / norm * tilt_deg, ty / norm * tilt_deg


def sample_plants(n: int, seed: int = 0, base_tilt_deg: float | None = None
                  ) -> list[PlantSample]:
    """``n`` plants of the family (:data:`RANGES`); plant i depends on (``seed``, i) only.
    ``base_tilt_deg``: every base tilted this far from level (:func:`levelled_tilt_deg`)
    instead of the shipped rig's tilt; not a draw, so the draws stay the same."""
    if n < 1:
        raise ValueError(f"n = {n}: must be >= 1")
    tilt = None if base_tilt_deg is None else list(levelled_tilt_deg(base_tilt_deg))
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        drawn: dict[str, Any] = {}
        for r in RANGES:
            v = rng.uniform(r.lo, r.hi, 4 if r.per_tendon else None)
            drawn[r.key] = [float(x) for x in v] if r.per_tendon else float(v)
        geometry_seed, tracker_seed = (int(x) for x in rng.integers(0, 2**31 - 1, 2))
        true_len = drawn["length_mm"]
        drawn_len = true_len * (1.0 + drawn["length_error_pct"] / 100.0)
        count = max(2, round(drawn_len / DISK_SPACING_MM))
        robot = {"length_mm": drawn_len, "disk_count": count,
                 "disk_spacing_mm": drawn_len / count}
        d_nominal = load_rig().robot.tendon_radius_mm
        plant: dict[str, Any] = {
            "length_error_mm": true_len - drawn_len,
            "tendon_radius_error_mm": [e / 100.0 * d_nominal
                                       for e in drawn["tendon_radius_error_pct"]],
            "geometry_seed": geometry_seed,
            "tracker": {"seed": tracker_seed, "noise_mm": drawn["plant.tracker.noise_axial_mm"]
                        / drawn["tracker_depth_ratio"]}}
        if tilt is not None:
            plant["base_tilt_deg"] = tilt
        skipped = []
        for r in RANGES:
            if not r.key.startswith("plant."):
                continue
            path = r.key.split(".")[1:]
            if _has_field(PlantParams, path):
                _set(plant, path, drawn[r.key])
            else:
                skipped.append(r.key)
        out.append(PlantSample(i, seed, true_len, robot, plant, drawn["payload_g"], drawn,
                               tuple(skipped)))
    return out


# ------------------------------------------------------------------------------- rig files


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{v!r} has no TOML form here")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def rig_toml(data: Mapping[str, Any]) -> str:
    """A rig dict (as ``tomllib`` reads a rig file) as TOML text: top-level keys, then each
    table and its sub-tables."""
    lines: list[str] = []

    def table(name: str, body: Mapping[str, Any]) -> None:
        if name:
            lines.extend(["", f"[{name}]"])
        subs = []
        for k, v in body.items():
            if isinstance(v, Mapping):
                subs.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, v in subs:
            table(f"{name}.{k}" if name else k, v)

    table("", data)
    return "\n".join(lines).lstrip("\n") + "\n"


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) \
            else v
    return out


def write_rigs(sample: PlantSample, folder: Path) -> tuple[Path, Path]:
    """``folder/plant.toml`` (the simulator's: the shipped rig with the sample's ``[robot]``
    and ``[plant]``, unloaded) and ``folder/rig.toml`` (the controller's: the same without a
    ``[plant]`` section); both loaded back with ``load_rig`` to check them."""
    from controller.records.atomic_io import atomic_write_text

    folder.mkdir(parents=True, exist_ok=True)
    base = tomllib.loads(default_rig_path().read_text())
    data = _merge(base, {"name": f"robustness-{sample.key}", "robot": sample.robot,
                         "plant": sample.plant})
    ctrl = {k: v for k, v in data.items() if k != "plant"}
    plant_path, ctrl_path = folder / "plant.toml", folder / "rig.toml"
    head = (f"# benchmarks.robustness {sample.key} (seed {sample.seed}): {{}}\n")
    atomic_write_text(plant_path, head.format("the simulator's rig, hidden [plant] included")
                      + rig_toml(data))
    atomic_write_text(ctrl_path, head.format("the controller's rig: no plant section, no "
                                             "hidden truth") + rig_toml(ctrl))
    load_rig(plant_path)
    load_rig(ctrl_path)
    return plant_path, ctrl_path


# ------------------------------------------------------------------------------- one plant


def _tail(path: Path, lines: int = 3, n: int = 600) -> str:
    """The last ``lines`` lines of a console file after its first (the command), joined."""
    try:
        text = path.read_text(errors="replace").splitlines()[1:]
    except OSError:
        return ""
    return " | ".join(x.strip() for x in text[-lines:] if x.strip())[-n:]


def calibrate_plant(sample: PlantSample, plant_rig: Path, ctrl_rig: Path, folder: Path,
                    host: Any = None) -> tuple[Path, dict[str, Any]]:
    """``tdcr calibrate`` (zeroing and registration) of the unloaded plant on its own
    ``tdcr sim --lockstep``; (the calibration.json of its bundle, its figures). Raises
    RuntimeError naming what failed."""
    from calibration.bundle import load_bundle
    from simulator.sim_process import SimProcess
    from tdcr.experiments.controller_host import run_cli
    from tdcr.sim_check import truth_errors

    console = folder / "calibrate.log"
    with SimProcess("--lockstep", "--rig", str(plant_rig)) as sp:
        code = run_cli(["calibrate", "--rig", str(ctrl_rig), "--bus", sp.bus,
                        "--tracker-port", sp.pty, "--lockstep", "--skip-collection",
                        "--train", "none", "--no-progress", "--out",
                        str(folder / "calibration")], console,
                       host if host is not None and host.running else None,
                       CALIBRATE_TIMEOUT_S)
    if code != 0:
        raise RuntimeError(f"tdcr calibrate exited with {code}: {_tail(console)}")
    bundle = load_bundle(folder / "calibration", load_rig(ctrl_rig))
    summary = json.loads((bundle.path / "summary.json").read_text())
    # reporting only: the calibration against the plant's hidden values
    # (the circle scales with the length: the bend, and the tip check's 0.62 rad, stay)
    truth = truth_errors(load_rig(plant_rig), bundle.calibration.zeroing,
                         bundle.calibration.registration)
    return bundle.path / "calibration.json", {
        "bundle": str(bundle.path),
        "registration_residual_rms_mm": summary["registration_residual_rms_mm"],
        "robot_time_s": summary["robot_time_s"], "zero_mm": summary["zero_mm"],
        "truth_errors": truth}


def plant_session(sample: PlantSample, model: str = DEFAULT_INVERSE_MODEL) -> Any:
    """The plant's learning session: the suite's free-space CCMINN session on its circle,
    its payload hung, on the rig's own controller settings (``model``: the de novo network,
    ``tdcr run --model``)."""
    from tdcr.experiments.sessions import Session

    return Session(sample.key, "robustness", "circle", model, loops=SESSION_LOOPS,
                   loop_period_s=LOOP_PERIOD_S,
                   sim_set=(f"plant.payload_g={sample.payload_g!r}",),
                   trajectory_size=(f"diameter_mm={sample.circle_diameter_mm!r}",),
                   controller_set=())


def run_plant(sample: PlantSample, folder: Path, host: Any = None,
              say: Callable[[str], None] = lambda text: None, model: str = DEFAULT_INVERSE_MODEL
              ) -> dict[str, Any]:
    """Rig files, calibration and session of one plant into ``folder``; its record
    (:func:`plant_record`). Never raises for a failed step: the record says what failed."""
    from tdcr.experiments.sessions import run_session

    t0 = time.monotonic()
    threshold = load_rig().learning.threshold_pct
    calib: dict[str, Any] | None = None
    res = None
    error = ""
    walls: dict[str, float] = {}
    try:
        plant_rig, ctrl_rig = write_rigs(sample, folder)
        calibration, calib = calibrate_plant(sample, plant_rig, ctrl_rig, folder, host)
        walls["calibration"] = time.monotonic() - t0
        say(f"{sample.key} calibrated ({walls['calibration']:.0f} s): registration residual "
            f"{calib['registration_residual_rms_mm']:.3f} mm")
        res = run_session(plant_session(sample, model), calibration, folder / "session",
                          rig_path=str(ctrl_rig), host=host if host and host.running else None,
                          sim_rig_path=str(plant_rig))
        walls["session"] = res.wall_s
    except Exception as exc:  # a failed plant is recorded with its reason, never dropped
        error = f"{type(exc).__name__}: {exc}"
    walls["total"] = time.monotonic() - t0
    rec = plant_record(sample, calib, res, threshold, walls, error)
    rec["out"] = str(folder)
    return rec


# ---------------------------------------------------------------------------------- records


def _num(v: Any) -> float | None:
    """A finite float, or None (JSON has no NaN)."""
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _clean(v: Any) -> Any:
    if isinstance(v, float):
        return _num(v)
    if isinstance(v, Mapping):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def safety_events(summary: Mapping[str, Any]) -> dict[str, Any]:
    """What the run's summary records of safety: its stop when not "run complete", the
    safety filter's non-OK verdict counts (clamps, rate limits, holds), learner restarts and
    the tip filter's gated frames (zero counts left out)."""
    stop = summary.get("stop", {})
    out: dict[str, Any] = {"stop": None if stop.get("reason") == "RUN_COMPLETE"
                           else stop.get("text") or stop.get("reason")}
    for name, n in (summary.get("safety") or {}).items():
        if name != "OK" and n:
            out[name.lower()] = int(n)
    if summary.get("learner_restarts"):
        out["learner_restarts"] = int(summary["learner_restarts"])
    gated = (summary.get("filter") or {}).get("gated")
    if gated:
        out["tracker_frames_gated"] = int(gated)
    return out


def plant_record(sample: PlantSample, calibration: Mapping[str, Any] | None, res: Any,
                 threshold_pct: float, wall_s: Mapping[str, float], error: str = ""
                 ) -> dict[str, Any]:
    """One plant's JSON record from its calibration figures (None: failed) and finished
    session (a ``SessionResult``, None: not run); ``error``: what failed before or around the
    session."""
    from tdcr.experiments.tables import session_row

    rec: dict[str, Any] = {"key": sample.key, "index": sample.index, "params": sample.params(),
                           "skipped": list(sample.skipped), "calibration": calibration,
                           "wall_s": dict(wall_s)}
    figures = dict.fromkeys(("mvdpe_mm", "true_mvdpe_mm", "true_maxvdpe_mm", "lmvdpe_mm",
                             "true_lmvdpe_mm", "loops_to_threshold", "loops_learning"))
    rec.update(figures, mvdpe_loop=None, application_reached=False, safety_events={},
               per_loop_mvdpe_mm=[], per_loop_true_mvdpe_mm=[], truth_error=None)
    reason = error
    if res is not None and not res.ok:
        reason = reason or res.error or "the session failed"
    if res is not None and res.summary is not None:
        row = session_row(res.summary, threshold_pct, res.truth)
        applied = _num(row.get("mvdpe_mm")) is not None
        if applied:  # the open-loop loop after learning
            rec.update(mvdpe_mm=row["mvdpe_mm"], true_mvdpe_mm=row["true_mvdpe_mm"],
                       true_maxvdpe_mm=row["true_maxvdpe_mm"], mvdpe_loop="application")
        elif _num(row.get("lmvdpe_mm")) is not None:  # never left learning: its last loop
            rec.update(mvdpe_mm=row["lmvdpe_mm"], true_mvdpe_mm=row["true_lmvdpe_mm"],
                       true_maxvdpe_mm=row["true_lmaxvdpe_mm"], mvdpe_loop="last learning")
        rec.update(lmvdpe_mm=row["lmvdpe_mm"], true_lmvdpe_mm=row["true_lmvdpe_mm"],
                   loops_to_threshold=row["loops_to_threshold"],
                   loops_learning=row["loops_learning"],
                   application_reached=row["application_reached"],
                   per_loop_mvdpe_mm=row["per_loop_mvdpe_mm"],
                   per_loop_true_mvdpe_mm=row["per_loop_true_mvdpe_mm"],
                   safety_events=safety_events(res.summary),
                   truth_error=res.truth_error or None)
        stop = res.summary.get("stop", {})
        if not reason and stop.get("reason") != "RUN_COMPLETE":
            reason = f"stopped: {stop.get('text') or stop.get('reason')}"
    elif not reason:
        reason = "no session"
    rec["completed"] = not reason
    rec["reason"] = reason or None
    return _clean(rec)


def summarize(records: Sequence[Mapping[str, Any]], wall_s: float,
              notes: Sequence[str] = (), options: Mapping[str, Any] | None = None
              ) -> dict[str, Any]:
    """The benchmark's JSON from the plants' records: the distribution and the goals."""
    total = len(records)
    completed = sum(1 for r in records if r.get("completed"))
    true = [r["true_mvdpe_mm"] for r in records if _num(r.get("true_mvdpe_mm")) is not None]
    loops = [r.get("loops_to_threshold") for r in records]
    reached = [n for n in loops if n is not None]
    dist = {"median": statistics.median(true) if true else None,
            "worst": max(true) if true else None, "n": len(true)}
    every = len(true) == total and total > 0  # a plant without a figure misses the goal
    lt_worst = max(reached) if reached else None
    lim = GOALS
    goals = [
        {"goal": f"true MVDPE median <= {lim['true_mvdpe_median_mm']:g} mm",
         "measured": dist["median"], "limit": lim["true_mvdpe_median_mm"],
         "met": every and dist["median"] <= lim["true_mvdpe_median_mm"]},
        {"goal": f"true MVDPE worst <= {lim['true_mvdpe_worst_mm']:g} mm",
         "measured": dist["worst"], "limit": lim["true_mvdpe_worst_mm"],
         "met": every and dist["worst"] <= lim["true_mvdpe_worst_mm"]},
        {"goal": f"loops to threshold <= {lim['loops_to_threshold_worst']} on every plant",
         "measured": lt_worst, "limit": lim["loops_to_threshold_worst"],
         "reached": f"{len(reached)}/{total}",
         "met": total > 0 and len(reached) == total
         and lt_worst <= lim["loops_to_threshold_worst"]},
        {"goal": "every session completed", "measured": f"{completed}/{total}",
         "limit": f"{total}/{total}", "met": total > 0 and completed == total},
    ]
    return _clean({
        "plants": [dict(r) for r in records], "completed": completed, "total": total,
        "true_mvdpe_mm": dist, "loops_to_threshold_worst": lt_worst,
        "loops_to_threshold_reached": len(reached), "goals": goals,
        "ranges": [dataclasses.asdict(r) for r in RANGES], "notes": list(notes),
        "options": dict(options or {}), "wall_s": wall_s})


def skipped_notes(samples: Sequence[PlantSample]) -> list[str]:
    """One note per sampled field this config does not have."""
    keys = sorted({k for s in samples for k in s.skipped})
    rng = {r.key: r for r in RANGES}
    return [f"{k}: not in this rig config (controller.rig_config); its range "
            f"{rng[k].lo:g}-{rng[k].hi:g} {rng[k].unit} was drawn but not applied"
            for k in keys]


# ------------------------------------------------------------------------------------ output


def _f(v: Any, fmt: str = ".2f") -> str:
    return "-" if _num(v) is None else format(float(v), fmt)


def _console() -> Any:
    from rich.console import Console

    return Console(width=None if sys.stdout.isatty() else 150)  # a log file: no 80 columns


def _max_abs(v: Any) -> float | None:
    return max(abs(x) for x in v) if v else None


def print_plants(records: Sequence[Mapping[str, Any]]) -> None:
    """Two tables of the plants: their parameters; calibration and the session's figures."""
    from rich.table import Table

    c = _console()
    t = Table(title="robustness: the plants (max |.| over the four tendons)")
    for col in ("plant", "L true mm", "drawn", "disks", "hole r err", "hole deg", "d mm",
                "E GPa", "mu", "slack", "noise mm", "lat ms", "load g", "circle mm"):
        t.add_column(col, justify="right")
    for r in records:
        p = r["params"]
        lat = p.get("tracker_latency_s")
        t.add_row(r["key"], _f(p["true_length_mm"], ".1f"), _f(p["drawn_length_mm"], ".1f"),
                  str(p["disk_count"]), _f(_max_abs(p.get("tendon_radius_error_mm"))),
                  _f(_max_abs(p.get("tendon_angle_error_deg")), ".1f"),
                  _f(p.get("backbone_diameter_mm"), ".3f"),
                  _f(p.get("backbone_modulus_gpa"), ".0f"), _f(p.get("friction_coeff")),
                  _f(_max_abs(p.get("tendon_slack_mm"))), _f(p.get("tracker_noise_mm")),
                  "-" if lat is None else f"{1e3 * lat:.0f}", _f(p.get("payload_g"), ".0f"),
                  _f(p.get("circle_diameter_mm"), ".0f"))
    c.print(t)
    t = Table(title="robustness: calibration and the learning session (mm; MVDPE after "
                    "learning: the open-loop loop, (L) the last learning loop)")
    for col in ("plant", "resid", "reg tip err", "loops<1%", "MVDPE", "true", "true max",
                "safety events", "wall s", "status"):
        t.add_column(col, justify="right")
    for r in records:
        cal = r.get("calibration") or {}
        ev = {k: v for k, v in (r.get("safety_events") or {}).items() if k != "stop"}
        t.add_row(r["key"], _f(cal.get("registration_residual_rms_mm"), ".3f"),
                  _f((cal.get("truth_errors") or {}).get("tip_error_xy_mm_at_bend")),
                  str(r.get("loops_to_threshold") or ("never" if r.get("per_loop_mvdpe_mm")
                                                      else "-")),
                  _f(r.get("mvdpe_mm")) + (" (L)" if r.get("mvdpe_loop") == "last learning"
                                           else ""),
                  _f(r.get("true_mvdpe_mm")), _f(r.get("true_maxvdpe_mm")),
                  " ".join(f"{k} {v}" for k, v in ev.items()) or "-",
                  _f((r.get("wall_s") or {}).get("total"), ".0f"),
                  "ok" if r.get("completed") else f"FAILED: {(r.get('reason') or '')[:200]}")
    c.print(t)


def print_goals(results: Mapping[str, Any]) -> None:
    """The distribution beside the goals."""
    d = results["true_mvdpe_mm"]

    def shown(g: Mapping[str, Any]) -> str:
        v = g["measured"]
        text = "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)
        return text + (f" ({g['reached']} plants reached it)" if "reached" in g else "")

    print_rows("robustness: the distribution beside the goals (issue 17)", [
        *((g["goal"], shown(g), f"{g['limit']}", "yes" if g["met"] else "NO")
          for g in results["goals"]),
        ("true MVDPE over plants (n)", f"median {_f(d['median'], '.3f')}, worst "
         f"{_f(d['worst'], '.3f')} ({d['n']} of {results['total']})", "", ""),
        ("wall time", f"{results['wall_s']:.0f} s", "", "")])


def run(n: int, seed: int, jobs: int, out: Path,
        say: Callable[[str], None] = print, base_tilt_deg: float | None = None,
        model: str = DEFAULT_INVERSE_MODEL) -> dict[str, Any]:
    """Sample ``n`` plants, run each (``jobs`` at a time) into ``out/<plant>``; the results.
    ``base_tilt_deg``: see :func:`sample_plants`; ``model``: :func:`plant_session`."""
    from tdcr.experiments.controller_host import ControllerHost, session_env

    if jobs < 1:
        raise ValueError(f"jobs = {jobs}: must be >= 1")
    t0 = time.monotonic()
    samples = sample_plants(n, seed, base_tilt_deg)
    notes = skipped_notes(samples)
    for note in notes:
        say(f"note: {note}")
    host = ControllerHost(session_env())
    if not host.try_start():
        say(f"no controller host ({host.error}): a new interpreter per command")
    lock = threading.Lock()
    done = {"n": 0}

    def tell(text: str) -> None:
        with lock:
            say(f"{time.monotonic() - t0:7.1f} s  {text}")

    def one(s: PlantSample) -> dict[str, Any]:
        rec = run_plant(s, out / s.key, host, tell, model)
        with lock:
            done["n"] += 1
        status = "ok" if rec["completed"] else f"FAILED ({rec['reason'][:300]})"
        loops = (f"MVDPE per loop {' '.join(_f(v) for v in rec['per_loop_mvdpe_mm'])} mm "
                 f"(true {' '.join(_f(v) for v in rec['per_loop_true_mvdpe_mm'])}); "
                 if rec["per_loop_mvdpe_mm"] else "")
        tell(f"[{done['n']}/{n}] {s.key} L {s.true_length_mm:.0f} mm, {s.payload_g:.0f} g "
             f"({rec['wall_s']['total']:.0f} s): {loops}{status}")
        return rec

    records: dict[int, dict[str, Any]] = {}
    try:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(one, s): s for s in samples}
            for fut in as_completed(futures):
                records[futures[fut].index] = fut.result()
    finally:
        host.close()
    return summarize([records[s.index] for s in samples], time.monotonic() - t0, notes,
                     {"plants": n, "seed": seed, "jobs": jobs, "out": str(out),
                      "session_loops": SESSION_LOOPS, "loop_period_s": LOOP_PERIOD_S,
                      "base_tilt_deg": base_tilt_deg, "model": model})


def main(argv: list[str] | None = None) -> int:
    """Run the family, print the tables beside the goals, write JSON; 0 (the goals are
    reported, not an exit status), 2 for bad arguments."""
    from tdcr.experiments.protocol import CCMINN_MODELS

    p = parser(__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=12, help="plants to sample (default 12)")
    p.add_argument("--seed", type=int, default=0, help="the family's seed (default 0)")
    p.add_argument("--jobs", type=int, default=2, help="plants run at once (default 2)")
    p.add_argument("--out", type=Path, help="keep every plant's rig files, calibration "
                   "bundle and run folder here (default: a new temporary folder)")
    p.add_argument("--base-tilt-deg", type=float, metavar="DEG",
                   help="every robot's base this far from level (deg, in the shipped rig's "
                        "direction), as a lab that levelled its base has it (default: the "
                        "shipped rig's 0.4, -0.3 deg)")
    p.add_argument("--model", default=DEFAULT_INVERSE_MODEL, choices=CCMINN_MODELS,
                   help=f"the de novo CCMINN of every session (default {DEFAULT_INVERSE_MODEL}"
                        ": with the pull input, docs/models.md; ccminn: the paper's input)")
    args = p.parse_args(argv)
    if args.plants < 1 or args.jobs < 1:
        p.error("--plants and --jobs must be >= 1")
    if args.base_tilt_deg is not None:
        try:
            levelled_tilt_deg(args.base_tilt_deg)
        except ValueError as exc:
            p.error(f"--base-tilt-deg: {exc}")
    out = args.out or Path(tempfile.mkdtemp(prefix="tdcr-robustness-"))
    out.mkdir(parents=True, exist_ok=True)
    tilt = ("" if args.base_tilt_deg is None else
            f", every base {args.base_tilt_deg:g} deg from level")
    print(f"benchmarks.robustness: {args.plants} plants (seed {args.seed}{tilt}, {args.model}), "
          f"{args.jobs} at a time -> {out}")
    results = run(args.plants, args.seed, args.jobs, out, base_tilt_deg=args.base_tilt_deg,
                  model=args.model)
    results["machine"] = machine_info()
    print_plants(results["plants"])
    print_goals(results)
    atomic_write_json(out / "results.json", results)
    write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
