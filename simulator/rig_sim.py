"""The simulated rig: actuators, plant and tracker advanced together on one simulated clock.

Per step of ``dt_s`` (1 ms by default): the four modules move towards their targets against the
tendon tensions of the last plant solve; the plant is solved at the new module positions; the
tracker model sees the new tip pose (it samples its own 60 Hz frames). The device emulators
(EPOS4 nodes, NDI tracker) sit on top of this object; nothing here knows a wire protocol.

At power-on the modules stand at encoder zero with the tendons just taut (no pretension):
finding the pretensioned zero is the calibration's job. ``plant.zero_mm`` is the hidden truth.
"""

from __future__ import annotations

import numpy as np

from controller.rig_config import RigConfig
from simulator.actuation import TendonActuators
from simulator.plant import Plant
from simulator.tracker_model import TrackerFrame, TrackerModel

__all__ = ["DEFAULT_STEP_S", "SimulatedRig"]

DEFAULT_STEP_S = 1e-3  # actuation and plant rate: 1 kHz


class SimulatedRig:
    """Plant + actuation + tracker model; ``advance`` moves the simulated clock on."""

    def __init__(self, rig: RigConfig, step_s: float = DEFAULT_STEP_S) -> None:
        if not 1e-5 <= step_s <= 0.02:
            raise ValueError(f"step_s = {step_s!r}: must be in [1e-5, 0.02] s")
        self.rig = rig
        self.step_s = float(step_s)
        self.plant = Plant(rig)
        self.actuators = TendonActuators(rig.drives, rig.plant.actuation)
        self.actuators.step(self.step_s, np.zeros(4))  # compile the kernel now (reset below)
        self.tracker = TrackerModel(rig.plant.tracker, rig.tracker.frame_rate_hz)
        self.t_s = 0.0
        self.steps = 0
        self.reset()

    def reset(self, module_mm: np.ndarray | None = None) -> None:
        """Modules at rest at ``module_mm`` (default: encoder zero), plant solved there."""
        q = np.zeros(4) if module_mm is None else np.asarray(module_mm, dtype=float)
        self.actuators.reset(q)
        self.plant.reset(self.actuators.positions_mm)
        self.tracker.update(self.t_s, self.plant.state.tip_mm, self.plant.state.tip_R)

    def set_targets_mm(self, targets_mm: np.ndarray) -> None:
        """Module position targets (4,) mm, + = pulled in."""
        self.actuators.set_targets_mm(targets_mm)

    def step(self) -> None:
        """One step of ``step_s``."""
        state = self.plant.state
        self.actuators.step(self.step_s, state.tensions_n)
        self.plant.solve(self.actuators.positions_mm)
        self.steps += 1
        self.t_s = self.steps * self.step_s  # no drift from summing dt
        self.tracker.update(self.t_s, state.tip_mm, state.tip_R)

    def advance(self, duration_s: float) -> None:
        """Run whole steps until ``duration_s`` more simulated time has passed."""
        end = self.steps + round(duration_s / self.step_s)
        while self.steps < end:
            self.step()

    def latest_frame(self) -> TrackerFrame | None:
        """Newest tracker frame available now."""
        return self.tracker.latest(self.t_s)
