"""Pre-flight checks before calibration: drives enabled, encoders counting, tool in view.

Each check returns a :class:`Check` naming what was tested, whether it passed, what was seen
and, when it failed, what to check on the rig. :func:`run_preflight` runs them in order (a
later check needs the earlier ones: no encoder test on drives that are not enabled) and returns
a :class:`PreflightReport`; ``report.raise_if_failed()`` raises :class:`PreflightError` listing
every failure.

The encoder check releases each tendon by a small amount and back (releasing never loads a
tendon), so it is safe whatever the slack; units mm of module travel (+ = pulled in).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from calibration.rig_io import RigIO, RigIOError

__all__ = [
    "ENCODER_TEST_MM",
    "Check",
    "PreflightError",
    "PreflightReport",
    "check_drives",
    "check_encoders",
    "check_tracker",
    "run_preflight",
]

ENCODER_TEST_MM = 0.2  # each module released by this much and back
ENCODER_TOLERANCE = 0.25  # fraction of the test move the encoder may be off
TRACKER_TEST_S = 2.0  # robot time of tracker frames looked at: 0.5 s (30 frames) was one
# dropout burst from a refusal (a burst of 8 frames, 1 plant in 12 of benchmarks.robustness)
MIN_VISIBLE_FRACTION = 0.8


class PreflightError(RuntimeError):
    """One or more pre-flight checks failed; the message lists each with what to check."""


@dataclass(frozen=True)
class Check:
    """One pre-flight check: ``name``, ``ok``, ``detail`` (what was seen), ``hint`` (what to
    check on the rig when it failed)."""

    name: str
    ok: bool
    detail: str
    hint: str = ""


@dataclass
class PreflightReport:
    """The checks in the order they ran."""

    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when every check passed."""
        return bool(self.checks) and all(c.ok for c in self.checks)

    def failures(self) -> list[Check]:
        """The failed checks."""
        return [c for c in self.checks if not c.ok]

    def raise_if_failed(self) -> None:
        """Raise PreflightError naming every failed check and what to check."""
        bad = self.failures()
        if bad:
            raise PreflightError("pre-flight failed: " + "; ".join(
                f"{c.name}: {c.detail} -> {c.hint}" for c in bad))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {"ok": self.ok, "checks": [asdict(c) for c in self.checks]}


def check_drives(drives: Any) -> Check:
    """All four drives answer and are operation enabled (enables them once if not)."""
    if not drives.all_enabled:
        try:
            drives.enable()
        except Exception as exc:  # the driver's message names the nodes and their states
            return Check("drives", False, str(exc),
                         "drive power and enable input, CAN wiring and termination, node ids "
                         "(drives.node_ids) and bit rate (bus.bitrate); a FAULT names its EMCY")
    states = [drives.status(i) for i in range(len(drives.node_ids))]
    bad = [s for s in states if s.state is None or s.state.name != "OPERATION_ENABLED"
           or s.lost]
    if bad or drives.safe_state:
        text = ", ".join(f"node {s.node_id} {s.state.name if s.state else 'silent'}"
                         f"{' (' + s.lost + ')' if s.lost else ''}" for s in bad)
        return Check("drives", False, text or drives.safe_reason,
                     "drive power, CAN wiring, node ids (drives.node_ids)")
    return Check("drives", True, "nodes " + ", ".join(str(s.node_id) for s in states) +
                 " operation enabled")


def check_encoders(io: RigIO, move_mm: float = ENCODER_TEST_MM) -> Check:
    """Release each tendon by ``move_mm`` and back; its encoder must follow."""
    start = io.position_mm
    io.targets_mm[:] = start
    problems = []
    seen = []
    for i in range(4):
        target = start.copy()
        target[i] -= move_mm
        io.move_to(target, settle_ticks=10)
        moved = start[i] - io.position_mm[i]
        others = np.delete(io.position_mm - start, i)
        io.move_to(start, settle_ticks=3)
        seen.append(f"{moved:.3f}")
        node = io.drives.node_ids[i]
        if abs(moved - move_mm) > ENCODER_TOLERANCE * move_mm:
            problems.append(f"tendon {i + 1} (node {node}) commanded -{move_mm:g} mm, encoder "
                            f"moved {-moved:.3f} mm")
        elif np.max(np.abs(others)) > ENCODER_TOLERANCE * move_mm:
            problems.append(f"moving tendon {i + 1} (node {node}) also moved another encoder "
                            f"by {np.max(np.abs(others)):.3f} mm")
    if problems:
        return Check("encoders", False, "; ".join(problems),
                     "encoder cable and its connector on the drive, motor power, that "
                     "drives.node_ids lists the drives in tendon order, the lead-screw coupling")
    return Check("encoders", True, f"released {move_mm:g} mm each: encoders moved "
                 f"{', '.join(seen)} mm")


def check_tracker(io: RigIO, seconds: float = TRACKER_TEST_S) -> Check:
    """The tracker answers and sees the tool (and, when one is configured, the reference tool
    on the robot's base), inside its measurement volume."""
    if io.tracker is None:
        return Check("tracker", False, "no tracker connected",
                     "the serial cable, tracker.port and tracker.baud")
    io.clear_frames()
    try:
        io.hold(seconds)
    except RigIOError as exc:
        return Check("tracker", False, str(exc), "the drives (they stopped during the check)")
    frames = list(io.frames)
    if not frames:
        return Check("tracker", False, f"no tracking reply in {seconds:g} s",
                     "the tracker's power and serial cable, tracker.port, tracker.baud, that "
                     "tracking was started")
    visible = [f for f in frames if f.visible]
    out = [f for f in visible if f.out_of_volume]
    frac = len(visible) / len(frames)
    no_ref = sum(f.reference_missing for f in frames)
    if (not visible or frac < MIN_VISIBLE_FRACTION) and 2 * no_ref >= len(frames) - len(visible):
        # the reference tool, more than the tip marker, is what is missing
        return Check("tracker", False, f"reference tool missing in {no_ref} of {len(frames)} "
                     "frames (the tip marker seen)", "line of sight to the reference marker on "
                     "the robot's base, its spheres, its ROM (tracker.reference_rom)")
    if not visible:
        return Check("tracker", False, f"tool missing in all {len(frames)} frames",
                     "line of sight to the tip marker, the marker spheres, the tool ROM "
                     "(tracker.tool_rom)")
    if out:
        return Check("tracker", False, f"tool outside the measurement volume in {len(out)} of "
                     f"{len(visible)} frames", "move the tracker so the robot is inside its "
                     "measurement volume")
    if frac < MIN_VISIBLE_FRACTION:
        return Check("tracker", False, f"tool visible in only {frac:.0%} of {len(frames)} "
                     "frames", "occlusions and reflections near the robot, the marker spheres")
    p = np.array([f.position_mm for f in visible])
    return Check("tracker", True, f"tool visible in {len(visible)}/{len(frames)} frames at "
                 f"({p[:, 0].mean():.1f}, {p[:, 1].mean():.1f}, {p[:, 2].mean():.1f}) mm")


def run_preflight(io: RigIO) -> PreflightReport:
    """Drives, then encoders (only with the drives enabled), then the tracker."""
    report = PreflightReport()
    drives = check_drives(io.drives)
    report.checks.append(drives)
    if drives.ok:
        try:
            report.checks.append(check_encoders(io))
        except RigIOError as exc:
            report.checks.append(Check("encoders", False, str(exc),
                                       "following error: the module is blocked or unpowered"))
        report.checks.append(check_tracker(io))
    else:
        report.checks.append(Check("encoders", False, "not tested: drives not enabled",
                                   "fix the drives first"))
        report.checks.append(Check("tracker", False, "not tested: drives not enabled",
                                   "fix the drives first"))
    return report
