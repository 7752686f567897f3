"""Rig configuration: one TOML file describes one rig.

The file is loaded into frozen dataclasses. Every value is checked on load; a bad value is refused
with a :class:`RigConfigError` naming the key, the value and the allowed range, and an unknown key
is refused too (a typo must not silently fall back to a default).

Units: mm, s, rad, N, g, Hz as the field names say. The ``[plant]`` section describes the simulated
plant only (the real rig ignores it): its values are what the simulator knows and the controller
must not assume (hidden registration, hidden slack, friction, ...).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_bridge.ndi.tcp import is_tcp_port, parse_tcp_port

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "ActuationParams",
    "BusConfig",
    "CalibrationConfig",
    "DrivesConfig",
    "FeedbackConfig",
    "IgtlConfig",
    "LearningConfig",
    "LoopConfig",
    "PlantParams",
    "RigConfig",
    "RigConfigError",
    "RobotConfig",
    "SafetyConfig",
    "TrackerConfig",
    "TrackerSimParams",
    "default_rig_path",
    "load_rig",
]


class RigConfigError(ValueError):
    """A rig file value is missing, of the wrong type, out of range or unknown."""


def _f(default: Any, lo: float | None = None, hi: float | None = None, doc: str = "",
       choices: tuple[str, ...] | None = None, length: int | None = None) -> Any:
    """A dataclass field with its allowed range kept in the metadata."""
    meta = {"lo": lo, "hi": hi, "doc": doc, "choices": choices, "length": length}
    if isinstance(default, (list, tuple)):
        value = tuple(default)
        return field(default_factory=lambda: value, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RobotConfig:
    """Geometry of the single-segment spacer-disk manipulator (what the controller knows)."""

    length_mm: float = _f(200.0, 20.0, 2000.0, "backbone length s")
    tendon_radius_mm: float = _f(8.0, 1.0, 100.0, "distance D of the tendon holes from the axis")
    disk_count: int = _f(10, 2, 60, "spacer disks above the base disk (the last is the tip disk)")
    disk_spacing_mm: float = _f(20.0, 1.0, 200.0, "backbone length between two disks")


@dataclass(frozen=True)
class BusConfig:
    """How the controller reaches the CAN bus."""

    interface: str = _f("socketcan", doc="socketcan | remote | virtual",
                        choices=("socketcan", "remote", "virtual"))
    channel: str = _f("can0", doc="SocketCAN interface, remote URL (ws://127.0.0.1:PORT/) or "
                      "virtual channel name")
    bitrate: int = _f(1_000_000, 10_000, 1_000_000, "CAN bit rate in bit/s")


@dataclass(frozen=True)
class DrivesConfig:
    """Four EPOS4 drives on linear modules; tendon i on node_ids[i-1]."""

    node_ids: tuple[int, ...] = _f((1, 2, 3, 4), 1, 127, "CANopen node id of each tendon's drive",
                                   length=4)
    encoder_counts_per_turn: int = _f(4096, 16, 1 << 24, "quadrature counts per motor turn")
    gear_ratio: float = _f(4.4, 1.0, 1000.0, "motor turns per lead-screw turn")
    lead_mm: float = _f(1.0, 0.05, 50.0, "lead-screw advance per screw turn")
    max_velocity_mm_s: float = _f(20.0, 0.1, 500.0, "profile / CSP velocity limit")
    max_accel_mm_s2: float = _f(200.0, 1.0, 50_000.0, "acceleration limit")
    following_error_window_mm: float = _f(2.0, 0.01, 50.0, "drive faults beyond this error")
    position_min_mm: float = _f(-25.0, -500.0, 0.0, "software limit, pulled-out side")
    position_max_mm: float = _f(25.0, 0.0, 500.0, "software limit, pulled-in side")
    heartbeat_ms: int = _f(100, 10, 10_000, "drive heartbeat producer period")
    heartbeat_timeout_cycles: int = _f(10, 1, 10_000, "cycles beyond one heartbeat period "
                                       "without a drive's heartbeat before it is lost")
    master_node_id: int = _f(127, 1, 127, "this controller's node id in its own heartbeat")
    master_heartbeat_timeout_ms: int = _f(300, 10, 65_535, "a drive faults (EMCY 0x8130) "
                                          "after this long without the controller's heartbeat")
    tpdo_timeout_cycles: int = _f(5, 1, 10_000, "cycles without a TPDO before a drive is lost")

    @property
    def counts_per_mm(self) -> float:
        """Encoder counts per mm of linear-module travel."""
        return self.encoder_counts_per_turn * self.gear_ratio / self.lead_mm


@dataclass(frozen=True)
class TrackerConfig:
    """NDI Polaris on a serial port (or a Vega over Ethernet), one tool (marker) at the tip."""

    port: str = _f("/dev/ttyUSB0", doc="serial device of the tracker (or a pty path), or "
                   "tcp://HOST[:PORT] for an NDI Vega over Ethernet (port 8765 by default)")
    baud: int = _f(115200, 9600, 1_228_739, "baud rate after COMM (serial only; TCP has none)")
    tool_rom: str = _f("", doc="path of the tool's .rom file (empty: the placeholder, which only "
                       "the emulated tracker takes)")
    frame_rate_hz: float = _f(60.0, 1.0, 500.0, "tracker frame rate")
    latency_s: float = _f(0.014, 0.0, 0.5, "frame time to serial reply, used by the filter "
                          "(default: the mean measured on a Polaris Vega, 14.2 +- 1.8 ms)")
    reply_mode: str = _f("BX", doc="tracking reply format the loop requests: BX | TX",
                         choices=("BX", "TX"))
    request_timeout_s: float = _f(0.1, 0.005, 5.0, "unanswered tracking request resent after")
    marker_offset_mm: tuple[float, ...] = _f((0.0, 0.0, 11.1), -200.0, 200.0,
                                             "marker offset in the tip frame; z (along the "
                                             "tip axis) is taken as known, x and y are "
                                             "calibrated", length=3)
    reference_rom: str = _f("", doc="the reference tool fixed to the robot's base: its .rom file "
                            "(the tip is then measured relative to it, so a moved camera does "
                            "not move the robot's frame); \"placeholder\": the shipped "
                            "placeholder reference ROM (the emulated tracker's base reference "
                            "tool); empty: no reference, the tip is measured in the tracker "
                            "frame")


@dataclass(frozen=True)
class LoopConfig:
    """The control loop and the Kalman filter's noise model."""

    rate_hz: float = _f(250.0, 10.0, 1000.0, "control rate (SYNC rate)")
    measurement_noise_mm: float = _f(0.25, 0.001, 10.0, "tracker noise, 1 sigma per axis "
                                     "(default: NDI's 0.25 mm RMS volumetric accuracy of a "
                                     "Polaris Vicra / Spectra, taken per axis)")
    process_accel_mm_s2: float = _f(500.0, 0.1, 1e6, "white-acceleration spectral level")
    gate_sigma: float = _f(5.0, 1.0, 100.0, "Mahalanobis gate for tracker outliers")
    manoeuvre_sigma: float = _f(3.5, 1.0, 100.0, "normalised innovation above which a frame's "
                                "step gets more process noise (a turn of the tip)")
    manoeuvre_accel_mm_s2: float = _f(5e4, 0.0, 1e7, "white-acceleration level of the sharpest "
                                      "turn; widens the gate (0: the gate as set)")
    max_tip_speed_mm_s: float = _f(200.0, 0.0, 5000.0, "fastest plausible tip: two gated frames "
                                   "closer than this x dt plus noise are a jump, and the filter "
                                   "restarts with their velocity (0: never)")
    spin_us: float = _f(150.0, 0.0, 2000.0, "spin this long before each deadline")
    prewarm_us: float = _f(400.0, 0.0, 5000.0, "wake this long before each deadline, call "
                           "the model once on the last input (its code back in the caches), "
                           "spin the rest; 0: off (sleep to spin_us)")
    skip_policy: str = _f("skip", doc="ticks missed after an overrun: skip | catch_up",
                          choices=("skip", "catch_up"))
    rt_priority: int = _f(50, 1, 99, "SCHED_FIFO priority of the loop thread (when permitted)")
    cpu: int = _f(-1, -1, 1023, "pin the loop thread to this CPU (-1: no pinning)")
    gc_min_slack_ms: float = _f(1.0, 0.0, 100.0, "slack needed to collect garbage in a gap")


@dataclass(frozen=True)
class SafetyConfig:
    """Limits the safety filter enforces on every tick."""

    tendon_min_mm: float = _f(-20.0, -200.0, 0.0, "displacement limit, released side")
    tendon_max_mm: float = _f(20.0, 0.0, 200.0, "displacement limit, pulled-in side")
    tendon_rate_mm_s: float = _f(15.0, 0.01, 500.0, "setpoint rate limit")
    workspace_radius_mm: float = _f(130.0, 1.0, 2000.0, "largest desired tip distance from axis")
    tracker_lost_s: float = _f(0.5, 0.01, 60.0, "tracker outage before hold and stop learning")
    tracker_lost_stop_s: float = _f(10.0, 0.1, 3600.0, "held this long without the tracker "
                                    "(marker hidden, serial line gone), the run stops")
    stop_ramp_s: float = _f(2.0, 0.1, 60.0, "ramp time to the straight pose on stop")
    frame_jump_stop_mm: float = _f(15.0, 0.0, 1000.0, "a confirmed jump of the measured tip (the "
                                   "tip filter's) that lands farther than the tip can move "
                                   "(loop.max_tip_speed_mm_s) by more than this means the frame "
                                   "it is measured in moved (a bumped camera, or reference "
                                   "marker): the run stops, the robot must be re-registered "
                                   "(0: never)")
    out_of_travel: str = _f("hold", doc="a model output beyond the modules' travel: hold (the "
                            "last safe setpoint; a run stops when it lasts) | clamp (to the "
                            "tendon limits: the paper's limit protection, for experiments "
                            "with an unconverged model)", choices=("hold", "clamp"))


@dataclass(frozen=True)
class LearningConfig:
    """Online learning (Duan et al. 2025, sec. 2.3)."""

    pool_capacity: int = _f(100, 10, 100_000, "data cache pool size (points per loop)")
    threshold_pct: float = _f(1.0, 0.01, 50.0, "RMVDPE threshold, percent of the length")
    band_pct: float = _f(0.1, 0.0, 10.0, "hysteresis band around the threshold")
    ftrl_alpha: float = _f(1e-3, 1e-6, 10.0, "FTRL learning rate alpha")
    ftrl_beta: float = _f(0.0, 0.0, 100.0, "FTRL beta")
    ftrl_l1: float = _f(0.0, 0.0, 100.0, "FTRL L1 strength")
    ftrl_l2: float = _f(0.0, 0.0, 100.0, "FTRL L2 strength")
    ftrl_initial_accum: float = _f(1e-8, 0.0, 100.0, "FTRL initial accumulator value "
                                   "(TensorFlow's initial_accumulator_value)")
    ftrl_max_accum: float = _f(1e6, 1.0, 1e15, "FTRL per-coordinate accumulator cap, so steps "
                               "do not vanish on a drifting plant")
    limit_margin_mm: float = _f(0.5, 0.0, 10.0, "slack on the tendon limits when validating a "
                                "candidate's outputs on the pool")
    epochs_per_update: int = _f(500, 1, 10_000, "passes over the pool per update")
    batch_size: int = _f(100, 1, 100_000, "minibatch size (the pool's size: full batch)")
    average_share: float = _f(0.5, 0.0, 1.0, "share of an update's last steps whose iterates "
                              "are averaged into the candidate (0: the last iterate)")
    momentum: float = _f(0.9, 0.0, 0.999, "smoothing of the gradients fed to FTRL (the L1-type "
                         "MAPE loss keeps raw gradients large near the optimum)")
    fresh_accumulator: bool = _f(True, doc="each update restarts the FTRL accumulator at "
                                 "ftrl_initial_accum (a step-size schedule within the update)")
    refine_iterations: int = _f(400, 0, 100_000, "L-BFGS iterations on the pool's squared "
                                "length error after the FTRL steps, CCMINN's compiled "
                                "full-batch update only (0: FTRL alone, the paper's update)")
    refine_below_mm: float = _f(40.0, 0.0, 1000.0, "refine only a pool the current weights "
                                "miss by less than this at the tip (mean pulled-tendon error "
                                "x s / 2D, mm): a pool on one curve far off the path is better "
                                "left to FTRL, whose smaller step extrapolates better; with "
                                "the excitation a far pool spans a band, and is refined")
    replay_pools: int = _f(1, 0, 100, "an open path or streamed targets: earlier pools "
                           "trained again with each new one, so that the model keeps what it "
                           "learned where the path was before (0: the new pool alone, the "
                           "paper's update); a closed path's pool is its whole loop and is "
                           "always trained alone")
    pair_lengths: str = _f("command", doc="the cable lengths of a pool pair: command (the "
                           "setpoints sent, the model's outputs through the safety filter, as "
                           "the paper records them: the model learns the drives' lag too) | "
                           "encoder (the measured positions at the tip's time: the tip then "
                           "lags the path by the drives' lag)",
                           choices=("command", "encoder"))
    excitation_gain: float = _f(0.1, 0.0, 5.0, "while the model misses by more than "
                                "excitation_above_mm, the desired point is swept across the "
                                "path by up to this times the miss, so that the pool spans a "
                                "band (controller.learning.excitation); 0: no excitation, aim "
                                "included")
    excitation_above_mm: float = _f(4.0, 0.0, 1000.0, "the model's miss (mean of the last "
                                    "points, filtered tip against the setpoint) above which a "
                                    "learning loop is excited (an excited loop does not end "
                                    "learning)")
    excitation_max_mm: float = _f(40.0, 0.0, 100.0, "largest sweep amplitude, and largest "
                                  "aim until the aim is shown to work")
    excitation_aim_max_mm: float = _f(60.0, 0.0, 200.0, "largest aim once it is shown to work "
                                      "(the tip lands near the path: "
                                      "controller.learning.excitation)")
    excitation_period_s: float = _f(1.0, 0.01, 100.0, "period of the excitation's sine")
    excitation_aim: float = _f(1.0, 0.0, 2.0, "the sweep's centre is moved this fraction of "
                               "the model's mean signed miss (tip - setpoint) back, so that "
                               "the tip lands about the path and the pool holds pairs on it; "
                               "0: centred on the path")
    hold_for_update: bool = _f(True, doc="a loop that follows a pool handed to the learner "
                               "(a learning loop, or the first one after the switch to "
                               "application) starts when the update's weights are in (holding "
                               "its start point meanwhile, then hold_settle_s), so that every "
                               "loop is measured on one model")
    hold_settle_s: float = _f(0.3, 0.0, 10.0, "after the weights are in, the start point is "
                              "held this long more (the tip settles on the new model)")
    released_target: str = _f("antagonist", doc="what a released (slack) tendon's cable length "
                              "is trained towards: antagonist (2 s - its pulled partner's "
                              "length) | encoder (as measured)",
                              choices=("antagonist", "encoder"))
    learner_hung_s: float = _f(10.0, 1.0, 600.0, "a learner whose loop has not gone round for "
                               "this long (an update takes 0.1-1 s) counts as hung: it is "
                               "killed and restarted (controller.learning.supervisor)")
    max_learner_restarts: int = _f(3, 0, 100, "restarts of a dead or hung learner in one run; "
                                   "after them learning is switched off and the run goes on "
                                   "in application mode")


@dataclass(frozen=True)
class FeedbackConfig:
    """Closed-loop mode (``tdcr run --closed-loop``, ``controller.loop.feedback``): tracker feedback
    corrects the feed-forward cable lengths through the learned forward model's Jacobian.
    Corrections are cable lengths per antagonistic pair (mm, tendon i and i + 2 opposite)."""

    gain_per_s: float = _f(5.0, 0.0, 100.0, "integral gain: the tip error decays at this rate "
                           "(1/s) where the forward model's Jacobian is right")
    proportional: float = _f(0.0, 0.0, 2.0, "proportional gain on the same mapped error "
                             "(dimensionless; 0: integral only)")
    max_correction_mm: float = _f(2.0, 0.0, 20.0, "authority: largest correction of a "
                                  "tendon's cable length")
    max_rate_mm_s: float = _f(3.0, 0.01, 100.0, "largest rate of change of a tendon's "
                              "correction")
    damping: float = _f(1.0, 0.0, 100.0, "damped least squares lambda (mm of tip per mm of "
                        "cable)")
    jacobian_every_n_ticks: int = _f(10, 1, 100_000, "the Jacobian is recomputed at the actual "
                                     "cable lengths every this many ticks")
    freeze_s: float = _f(0.1, 0.0, 60.0, "without an accepted tracker frame the correction is "
                         "frozen; after this long it decays to zero at max_rate_mm_s (pure "
                         "feed-forward)")
    in_learning: bool = _f(False, doc="also correct in learning mode (false: the feed-forward "
                           "learns alone, feedback in application mode only)")
    repeat: bool = _f(True, doc="learn the error that repeats every trajectory loop and play it "
                      "back as a feed-forward (iterative learning); false: feedback alone")
    repeat_error_gain: float = _f(0.3, 0.0, 1.0, "share of a loop's mapped error learned into "
                                  "the next loop, on top of the integral's output")
    repeat_bins: int = _f(100, 3, 100_000, "memory bins per trajectory loop")
    repeat_lead_s: float = _f(0.05, 0.0, 1.0, "what is seen at t is learned into t minus this "
                              "(s): the delay from command to filtered tip")
    repeat_smooth: float = _f(0.25, 0.0, 1.0 / 3.0, "neighbours' weight in the memory's "
                              "three-bin smoothing (0.25: nothing passes at half the bin rate)")


@dataclass(frozen=True)
class IgtlConfig:
    """Targets streamed over OpenIGTLink (``tdcr run --igtl [HOST:]PORT``, docs/igtl.md)."""

    timeout_s: float = _f(1.0, 0.05, 60.0, "watchdog: no new target for this long while "
                          "running (the robot holds at the last one meanwhile), the run ramps "
                          "to straight and stops")
    first_target_s: float = _f(60.0, 1.0, 3600.0, "the robot waits straight this long for the "
                               "first target, then the run stops")
    publish_hz: float = _f(60.0, 1.0, 500.0, "tip and target transforms sent at most this "
                           "often (the tracker's frame rate)")


@dataclass(frozen=True)
class CalibrationConfig:
    """The calibration routine (``tdcr calibrate``): zeroing, pretension, registration."""

    pretension_mm: float = _f(0.2, 0.0, 5.0, "module travel past each taut point at the zero")
    release_mm: float = _f(3.0, 0.2, 20.0, "release before zeroing (more than any over-tension)")
    zero_rise_ma: float = _f(15.0, 2.0, 5000.0, "current rise above no-load ending a sweep")
    zero_max_travel_mm: float = _f(15.0, 0.5, 100.0, "a tendon still slack after this much "
                                   "reeling in is refused")
    move_speed_mm_s: float = _f(5.0, 0.01, 500.0, "ramp rate of calibration moves")
    registration_bend_rad: float = _f(1.2, 0.1, 2.5, "bend of the registration pose sweep")
    registration_directions: int = _f(8, 4, 64, "held directions per turn (a multiple of 4)")
    registration_max_rms_mm: float = _f(1.0, 0.01, 10.0, "refuse a registration whose pose "
                                        "residual RMS exceeds this")
    registration_outlier_k: float = _f(4.0, 1.0, 20.0, "robust-sigma threshold for dropping "
                                       "frames and poses")
    use_measured_latency: bool = _f(True, doc="run with the tracker latency the registration "
                                    "sweep measured (calibration.latency) instead of "
                                    "tracker.latency_s")


@dataclass(frozen=True)
class ActuationParams:
    """Simulated motor, linear module and position loop of one tendon."""

    bandwidth_hz: float = _f(30.0, 0.1, 1000.0, "closed position-loop bandwidth")
    max_velocity_mm_s: float = _f(40.0, 0.1, 1000.0, "motor speed limit at the module")
    max_force_n: float = _f(60.0, 0.1, 10_000.0, "force (current) limit at the module")
    force_per_amp_n: float = _f(40.0, 0.1, 10_000.0, "module force per motor ampere")
    no_load_current_a: float = _f(0.02, 0.0, 10.0, "current at zero tendon force")


@dataclass(frozen=True)
class TrackerSimParams:
    """Simulated tracker: what the real Polaris would do, with a hidden registration.

    Axes are the tracker frame's: z is the camera's viewing axis (see docs/plant.md)."""

    noise_mm: float = _f(0.08, 0.0, 10.0, "white measurement noise RMS per axis across the "
                         "viewing axis (tracker x and y)")
    noise_axial_mm: float = _f(0.20, 0.0, 10.0, "white measurement noise RMS along the viewing "
                               "axis (tracker z, depth)")
    bias_mm: float = _f(0.05, 0.0, 10.0, "slowly drifting bias: stationary RMS per axis of an "
                        "Ornstein-Uhlenbeck process (warm-up, temperature)")
    bias_time_s: float = _f(300.0, 1.0, 1e6, "correlation time of the drifting bias")
    outlier_prob: float = _f(0.002, 0.0, 0.5, "probability that a frame's position is off by "
                             "several mm (a reflection, a partly occluded sphere)")
    outlier_mm: float = _f(5.0, 0.0, 100.0, "typical outlier displacement: uniform in 0.5-1.5 "
                           "times this, in a random direction")
    latency_s: float = _f(0.011, 0.0, 0.5, "frame time to reply availability, the shortest")
    latency_jitter_s: float = _f(0.006, 0.0, 0.1, "latency jitter: uniform in [0, this] on top "
                                 "of latency_s (frames stay in order)")
    dropout_prob: float = _f(0.005, 0.0, 1.0, "share of frames that report the tool missing "
                             "(occlusion bursts)")
    dropout_burst_frames: float = _f(4.0, 1.0, 1000.0, "dropout burst length in frames (mean "
                                     "about this / (1 - dropout_prob)); 1: independent frames")
    max_facing_deg: float = _f(120.0, 0.0, 180.0, "the tool is missing when the angle between "
                               "the marker's +z and the direction to the camera exceeds this "
                               "(180: never)")
    volume_radius_mm: float = _f(1500.0, 10.0, 10_000.0, "measurement volume radius (tracker)")
    base_in_tracker_mm: tuple[float, ...] = _f((35.0, -20.0, -1200.0), -5000.0, 5000.0,
                                               "hidden: robot base origin in tracker frame",
                                               length=3)
    base_in_tracker_rotvec: tuple[float, ...] = _f((0.05, -0.03, 0.2), -math.pi, math.pi,
                                                   "hidden: rotation tracker<-base (rot. vector)",
                                                   length=3)
    marker_offset_mm: tuple[float, ...] = _f((0.8, -0.5, 11.2), -200.0, 200.0,
                                             "hidden: true marker offset in the tip frame",
                                             length=3)
    reference_in_base_mm: tuple[float, ...] = _f((-90.0, 70.0, -40.0), -2000.0, 2000.0,
                                                 "hidden: origin of the reference tool fixed "
                                                 "to the robot's base, in the base frame "
                                                 "(tracked when its ROM is loaded)", length=3)
    reference_in_base_rotvec: tuple[float, ...] = _f((0.0, 0.0, 0.4), -math.pi, math.pi,
                                                     "hidden: rotation base<-reference tool "
                                                     "(rot. vector)", length=3)
    reference_size_mm: float = _f(100.0, 10.0, 1000.0, "the reference tool's marker spread: "
                                  "its rotation noise is the position noise over this lever "
                                  "(the tip marker's: 50 mm)")
    seed: int = _f(1, 0, 2**31 - 1, "noise seed")


EXIT_GUIDE_MM = 20.0  # sheath exits sit this far below the base disk (plant geometry)


@dataclass(frozen=True)
class PlantParams:
    """Simulated mechanics (see docs/plant.md for the model and these defaults)."""

    backbone_diameter_mm: float = _f(1.5, 0.1, 20.0, "NiTi backbone rod diameter")
    backbone_modulus_gpa: float = _f(45.0, 1.0, 500.0, "backbone Young's modulus")
    backbone_density_g_cm3: float = _f(6.45, 0.1, 30.0, "backbone density (NiTi 6.45)")
    disk_mass_g: float = _f(1.2, 0.0, 1000.0, "mass of one spacer disk")
    tendon_stiffness_n_per_mm: float = _f(2.5, 0.01, 1e6, "axial stiffness EA/L of one tendon")
    tendon_outside_mm: float = _f(1000.0, 0.0, 5000.0, "tendon length from base disk to module")
    pretension_n: float = _f(0.5, 0.0, 100.0, "pretension at the straight pose after zeroing")
    friction_coeff: float = _f(0.1, 0.0, 2.0, "tendon-hole Coulomb coefficient (capstan)")
    hole_wrap_rad: float = _f(0.03, 0.0, 1.0, "wrap at a hole of a straight robot (clearance)")
    sheath_friction_coeff: float = _f(0.15, 0.0, 2.0, "tendon-sheath Coulomb coefficient")
    sheath_wrap_rad: float = _f(1.571, 0.0, 20.0, "total bend of the sheath, module to base")
    friction_transition_mm: float = _f(0.3, 0.001, 50.0, "tendon travel to reverse friction")
    gravity_m_s2: float = _f(9.81, 0.0, 30.0, "gravity magnitude (0: none)")
    gravity_dir: tuple[float, ...] = _f((0.0, 0.0, 1.0), -1.0, 1.0,
                                        "gravity direction in the base frame (robot hangs: +z)",
                                        length=3)
    payload_g: float = _f(0.0, 0.0, 2000.0, "tip payload mass")
    payload_mode: str = _f("hanging", doc="hanging (constant direction) | pulley",
                           choices=("hanging", "pulley"))
    pulley_mm: tuple[float, ...] = _f((150.0, 0.0, 250.0), -5000.0, 5000.0,
                                      "fixed pulley position in the base frame", length=3)
    tendon_slack_mm: tuple[float, ...] = _f((0.0, 0.0, 0.0, 0.0), -50.0, 50.0,
                                            "hidden: extra tendon length at the module zero",
                                            length=4)
    backbone_poisson: float = _f(0.33, 0.0, 0.5, "backbone Poisson ratio: GJ = EI / (1 + nu)")
    torsion: bool = _f(True, doc="the backbone twists under load (false: torsionally rigid, "
                                 "the model without torsion, for comparisons)")
    # the robot as built, not as drawn (hidden; docs/plant.md says how the defaults were chosen)
    length_error_mm: float = _f(-0.6, -50.0, 50.0, "hidden: true backbone length - robot.length_mm")
    disk_spacing_sd_mm: float = _f(0.1, 0.0, 5.0,
                                   "hidden: spread of the disks' spacing (seeded by geometry_seed)")
    tendon_radius_error_mm: tuple[float, ...] = _f(
        (0.15, -0.2, 0.25, -0.1), -5.0, 5.0,
        "hidden: each tendon's hole radius - robot.tendon_radius_mm", length=4)
    tendon_angle_error_deg: tuple[float, ...] = _f(
        (0.0, 0.8, -1.0, 0.6), -10.0, 10.0,
        "hidden: each tendon's hole angle - its nominal 0/90/180/270 deg (their mean is "
        "taken out: B's x axis is the best fit of the hole pattern)", length=4)
    tendon_exit_offset_mm: tuple[float, ...] = _f(
        (0.3, -0.2, 0.4, -0.3), -5.0, 5.0,
        f"hidden: radial offset of each sheath exit, {EXIT_GUIDE_MM:g} mm below the base disk, "
        "from its hole", length=4)
    base_tilt_deg: tuple[float, ...] = _f((0.4, -0.3), -10.0, 10.0,
                                          "hidden: base mounted tilted about its x and y axes",
                                          length=2)
    geometry_seed: int = _f(4, 0, 2**31 - 1, "seed of the disks' spacing errors")
    actuation: ActuationParams = field(default_factory=ActuationParams)
    tracker: TrackerSimParams = field(default_factory=TrackerSimParams)


@dataclass(frozen=True)
class RigConfig:
    """A whole rig: what ``load_rig`` returns."""

    name: str = _f("tdcr", doc="rig name, shown in logs and bundles")
    robot: RobotConfig = field(default_factory=RobotConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    drives: DrivesConfig = field(default_factory=DrivesConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    igtl: IgtlConfig = field(default_factory=IgtlConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    plant: PlantParams = field(default_factory=PlantParams)
    source: str = field(default="<defaults>", compare=False, metadata={"internal": True})

    def replace(self, **sections: Any) -> RigConfig:
        """A copy with whole sections or values replaced, checked like a loaded file."""
        return _check_cross(dataclasses.replace(self, **sections))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict, as a rig file would hold it (for snapshots)."""
        data = dataclasses.asdict(self)
        data.pop("source", None)
        return data


# --------------------------------------------------------------------------------------- loading


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _convert(key: str, tp: Any, meta: dict[str, Any], value: Any) -> Any:
    """Convert and range-check one value; raise RigConfigError naming the key."""
    lo, hi, choices, length = meta.get("lo"), meta.get("hi"), meta.get("choices"), \
        meta.get("length")
    rng = _range_text(lo, hi)
    origin = typing.get_origin(tp)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise RigConfigError(
                f"{key} = {value!r}: expected a list of {length or 'some'} numbers")
        if length is not None and len(value) != length:
            raise RigConfigError(f"{key} = {value!r}: expected {length} values, got {len(value)}")
        (elem_tp, _) = typing.get_args(tp)
        return tuple(_convert(f"{key}[{i}]", elem_tp, meta, v) for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise RigConfigError(f"{key} = {value!r}: expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RigConfigError(f"{key} = {value!r}: expected a whole number {rng}".rstrip())
        _check_range(key, value, lo, hi)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RigConfigError(f"{key} = {value!r}: expected a number {rng}".rstrip())
        value = float(value)
        if not math.isfinite(value):
            raise RigConfigError(f"{key} = {value!r}: must be finite {rng}".rstrip())
        _check_range(key, value, lo, hi)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise RigConfigError(f"{key} = {value!r}: expected a string")
        if choices and value not in choices:
            raise RigConfigError(f"{key} = {value!r}: must be one of {', '.join(choices)}")
        return value
    raise TypeError(f"unsupported field type {tp!r} for {key}")  # pragma: no cover


def _range_text(lo: float | None, hi: float | None) -> str:
    if lo is not None and hi is not None:
        return f"in [{lo:g}, {hi:g}]"
    if lo is not None:
        return f">= {lo:g}"
    if hi is not None:
        return f"<= {hi:g}"
    return ""


def _check_range(key: str, value: float, lo: float | None, hi: float | None) -> None:
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise RigConfigError(f"{key} = {value!r} is out of range: allowed {_range_text(lo, hi)}")


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise RigConfigError(f"{prefix or 'rig file'}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"[{prefix}]" if prefix else "top level"
        raise RigConfigError(
            f"unknown key {prefix + '.' if prefix else ''}{unknown[0]} in {where}; "
            f"known keys: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        if isinstance(tp, types.UnionType):  # pragma: no cover - not used
            tp = typing.get_args(tp)[0]
        if _is_dataclass_type(tp):
            kwargs[name] = _build(tp, value, key)
        else:
            kwargs[name] = _convert(key, tp, dict(fields[name].metadata), value)
    return cls(**kwargs)


def _check_cross(rig: RigConfig) -> RigConfig:
    """Checks that involve more than one value."""
    r = rig.robot
    if abs(r.disk_count * r.disk_spacing_mm - r.length_mm) > 1e-6 * r.length_mm:
        raise RigConfigError(
            f"robot.disk_count * robot.disk_spacing_mm = {r.disk_count} * {r.disk_spacing_mm:g} "
            f"= {r.disk_count * r.disk_spacing_mm:g} mm must equal robot.length_mm = "
            f"{r.length_mm:g} mm")
    if r.tendon_radius_mm >= r.length_mm / 4:
        raise RigConfigError(f"robot.tendon_radius_mm = {r.tendon_radius_mm:g} is out of range: "
                             f"must be below length_mm / 4 = {r.length_mm / 4:g}")
    if len(set(rig.drives.node_ids)) != 4:
        raise RigConfigError(f"drives.node_ids = {list(rig.drives.node_ids)}: ids must differ")
    if rig.drives.master_node_id in rig.drives.node_ids:
        raise RigConfigError(f"drives.master_node_id = {rig.drives.master_node_id} collides "
                             f"with drives.node_ids = {list(rig.drives.node_ids)}")
    s = rig.safety
    d = rig.drives
    if s.tendon_min_mm < d.position_min_mm or s.tendon_max_mm > d.position_max_mm:
        raise RigConfigError(
            f"safety.tendon_min_mm/tendon_max_mm = [{s.tendon_min_mm:g}, {s.tendon_max_mm:g}] "
            f"must lie inside drives.position_min_mm/position_max_mm = "
            f"[{d.position_min_mm:g}, {d.position_max_mm:g}]")
    g = rig.plant.gravity_dir
    if rig.plant.gravity_m_s2 > 0 and math.hypot(*g) < 1e-6:
        raise RigConfigError(f"plant.gravity_dir = {list(g)}: must not be the zero vector")
    if rig.calibration.registration_directions % 4:
        raise RigConfigError(
            f"calibration.registration_directions = {rig.calibration.registration_directions}"
            ": must be a multiple of 4 (the tendons' symmetry)")
    if rig.calibration.move_speed_mm_s > rig.drives.max_velocity_mm_s:
        raise RigConfigError(
            f"calibration.move_speed_mm_s = {rig.calibration.move_speed_mm_s:g} is out of "
            f"range: must not exceed drives.max_velocity_mm_s = {rig.drives.max_velocity_mm_s:g}")
    _check_tracker_port(rig.tracker.port)
    lp = rig.loop
    for name in ("spin_us", "prewarm_us"):
        if getattr(lp, name) * 1e-6 >= 1.0 / lp.rate_hz:
            raise RigConfigError(
                f"loop.{name} = {getattr(lp, name):g} is out of range: must be below the "
                f"period of loop.rate_hz = {lp.rate_hz:g} Hz ({1e6 / lp.rate_hz:g} us)")
    if rig.learning.band_pct >= rig.learning.threshold_pct:
        raise RigConfigError(
            f"learning.band_pct = {rig.learning.band_pct:g} is out of range: must be below "
            f"learning.threshold_pct = {rig.learning.threshold_pct:g}")
    return rig


def _check_tracker_port(port: str) -> None:
    """A device path, or a well-formed ``tcp://HOST[:PORT]``; no other URL scheme."""
    if is_tcp_port(port):
        try:
            parse_tcp_port(port)
        except ValueError as exc:
            raise RigConfigError(f"tracker.port = {port!r}: {exc}") from None
    elif "://" in port or not port:
        raise RigConfigError(f"tracker.port = {port!r}: expected a serial device path (e.g. "
                             "/dev/ttyUSB0) or tcp://HOST[:PORT] (an NDI Vega over Ethernet)")


def load_rig(path: str | Path | None = None, *, overrides: dict[str, Any] | None = None
             ) -> RigConfig:
    """Load and check a rig file (None: the shipped example rig).

    ``overrides`` is a nested dict merged over the file's contents before checking, e.g.
    ``{"plant": {"payload_g": 50.0}}``.
    """
    path = Path(path) if path is not None else default_rig_path()
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise RigConfigError(f"rig file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise RigConfigError(f"rig file {path} is not valid TOML: {exc}") from None
    if overrides:
        data = _merge(data, overrides)
    try:
        rig = _build(RigConfig, data, "")
    except RigConfigError as exc:
        raise RigConfigError(f"{path}: {exc}") from None
    rig = dataclasses.replace(rig, source=str(path))
    try:
        return _check_cross(rig)
    except RigConfigError as exc:
        raise RigConfigError(f"{path}: {exc}") from None


def overrides_from_assignments(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["plant.payload_g=50", "plant.payload_mode=\"pulley\""]`` -> a nested overrides dict
    for :func:`load_rig`. A value is read as TOML (numbers, booleans, arrays, quoted strings);
    a bare word that is not TOML is taken as a string (``plant.payload_mode=pulley``)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(parts):
            raise RigConfigError(f"override {item!r}: expected SECTION.KEY=VALUE, "
                                 "e.g. plant.payload_g=50")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise RigConfigError(f"override {item!r}: {p} is set twice")
        node[parts[-1]] = value
    return out


def rig_from_dict(data: dict[str, Any]) -> RigConfig:
    """Build and check a rig from a nested dict (as ``RigConfig.to_dict`` writes it)."""
    return _check_cross(_build(RigConfig, data, ""))


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def default_rig_path() -> Path:
    """The example rig shipped with the package."""
    return Path(__file__).with_name("rigs") / "default.toml"
