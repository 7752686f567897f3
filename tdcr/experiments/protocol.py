"""The paper's experiments (Duan et al. 2025, sec. 3) as sessions, and the one beyond them.

* ``free-space`` (sec. 3.1.1, Table 2): de novo CCMINN and FNN (one epoch on 100 CC samples),
  online learning on each trajectory until a loop's RMVDPE is below the threshold (1 %), then
  one open-loop loop (application mode, the model frozen). The FNN gets the paper's three
  learning loops.
* ``transfer`` (sec. 3.1.2, Table 3): each free-space CCMINN open loop on the two other
  trajectories.
* ``constant-load`` / ``variable-load`` (sec. 3.2, Tables 4-5): the free-space CCMINN of the
  same trajectory and repeat learning again with a 50 g payload hanging from the tip, or
  pulled through a fixed pulley, then one open-loop loop.
* ``closed-loop`` (beyond the paper): the learned model of each condition with the tracker
  feedback through the learned forward model's Jacobian (``tdcr run --closed-loop``), beside
  the same model's pure feed-forward open-loop loop.

Every trajectory is repeated ``repeats`` times (the paper: three); repeat r seeds the de novo
pretraining and the simulated tracker's noise.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from controller.model_names import DEFAULT_INVERSE_MODEL, INVERSE_MODEL_NAMES
from tdcr.experiments.sessions import Session, SessionResult

__all__ = [
    "CONDITIONS",
    "DEPENDS",
    "EXPERIMENTS",
    "TRAJECTORIES",
    "SuiteOptions",
    "closed_loop_sessions",
    "experiment_key",
    "free_space_sessions",
    "load_sessions",
    "resolve_names",
    "transfer_sessions",
]

TRAJECTORIES = ("circle", "rectangle", "triangle")
EXPERIMENTS = ("free-space", "transfer", "constant-load", "variable-load", "closed-loop")
#: the simulator's plant settings of each condition (the controller's rig is the same)
CONDITIONS: dict[str, tuple[str, ...]] = {
    "free_space": (),
    "constant_load": ("plant.payload_g=50", "plant.payload_mode=hanging"),
    "variable_load": ("plant.payload_g=50", "plant.payload_mode=pulley"),
}
#: what each experiment needs run before it
DEPENDS: dict[str, tuple[str, ...]] = {
    "free-space": (),
    "transfer": ("free-space",),
    "constant-load": ("free-space",),
    "variable-load": ("free-space",),
    "closed-loop": ("free-space", "constant-load", "variable-load"),
}


#: the CCMINN networks a suite can run (docs/models.md: the paper's input, the pull input)
CCMINN_MODELS = tuple(n for n in INVERSE_MODEL_NAMES if n.startswith("ccminn"))


@dataclass(frozen=True)
class SuiteOptions:
    """How the suite runs (defaults: the paper's protocol at 10 s per loop)."""

    repeats: int = 3
    max_loops: int = 10  # loops of a learning session at most, its open-loop run included
    fnn_loops: int = 3  # the paper's FNN learning loops (its Table 2: first and third)
    loop_period_s: float = 10.0
    closed_loop_loops: int = 3  # the first ones let the correction and its repeating-error
    # memory settle (the memory plays from the second loop on); the last is reported
    closed_loop_repeats: int = 1  # beyond the paper: one run per trajectory and condition
    trajectories: tuple[str, ...] = TRAJECTORIES
    jobs: int = 2
    ccminn_model: str = DEFAULT_INVERSE_MODEL  # the free-space sessions' de novo CCMINN

    def __post_init__(self) -> None:
        for name in ("repeats", "max_loops", "fnn_loops", "closed_loop_loops",
                     "closed_loop_repeats", "jobs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)}: must be >= 1")
        if not 1.0 <= self.loop_period_s <= 600.0:
            raise ValueError(f"loop_period_s = {self.loop_period_s}: must be in [1, 600] s")
        if self.ccminn_model not in CCMINN_MODELS:
            raise ValueError(f"ccminn_model = {self.ccminn_model!r}: choose from "
                             f"{', '.join(CCMINN_MODELS)}")
        unknown = [t for t in self.trajectories if t not in TRAJECTORIES]
        if unknown or not self.trajectories:
            raise ValueError(f"trajectories {unknown or '()'}: choose from {TRAJECTORIES}")


def experiment_key(name: str) -> str:
    """``free-space`` -> ``free_space`` (the results' key)."""
    return name.replace("-", "_")


def resolve_names(names: list[str]) -> list[str]:
    """The requested experiments (``all`` for every one) with what they depend on, in order."""
    wanted: set[str] = set()
    for n in names:
        if n == "all":
            wanted.update(EXPERIMENTS)
        elif n in EXPERIMENTS:
            wanted.add(n)
            wanted.update(DEPENDS[n])
            for d in DEPENDS[n]:
                wanted.update(DEPENDS[d])
        else:
            raise ValueError(f"unknown experiment {n!r}; valid: {', '.join(EXPERIMENTS)}, all")
    return [e for e in EXPERIMENTS if e in wanted]


def _seed_set(repeat: int) -> tuple[str, ...]:
    return (f"plant.tracker.seed={repeat}",)


def free_space_sessions(o: SuiteOptions) -> list[Session]:
    """CCMINN and FNN, de novo, every trajectory and repeat."""
    out = []
    for traj in o.trajectories:
        for r in range(o.repeats):
            out.append(Session(f"{traj}-ccminn-r{r}", "free-space", traj, o.ccminn_model,
                               repeat=r, loops=o.max_loops,
                               loop_period_s=o.loop_period_s, sim_set=_seed_set(r)))
            out.append(Session(f"{traj}-fnn-r{r}", "free-space", traj, "fnn", repeat=r,
                               loops=o.fnn_loops, loop_period_s=o.loop_period_s,
                               sim_set=_seed_set(r)))
    return out


def _trained(fs: Mapping[str, SessionResult], traj: str, r: int) -> Path | None:
    res = fs.get(f"{traj}-ccminn-r{r}")
    return res.weights_final if res is not None and res.ok and res.weights_final.exists() \
        else None


def transfer_sessions(o: SuiteOptions, fs: Mapping[str, SessionResult]) -> list[Session]:
    """Each free-space CCMINN, open loop, on the other trajectories."""
    out = []
    for src in o.trajectories:
        for dst in o.trajectories:
            if dst == src:
                continue
            for r in range(o.repeats):
                w = _trained(fs, src, r)
                if w is None:
                    continue
                out.append(Session(f"{src}-to-{dst}-r{r}", "transfer", dst, o.ccminn_model,
                                   repeat=r, loops=1, loop_period_s=o.loop_period_s, learning=False,
                                   weights=w, sim_set=_seed_set(r)))
    return out


def load_sessions(o: SuiteOptions, fs: Mapping[str, SessionResult], condition: str
                  ) -> list[Session]:
    """The free-space CCMINN of each trajectory learning again under ``condition``'s load."""
    exp = condition.replace("_", "-")
    out = []
    for traj in o.trajectories:
        for r in range(o.repeats):
            w = _trained(fs, traj, r)
            if w is None:
                continue
            out.append(Session(f"{traj}-ccminn-r{r}", exp, traj, o.ccminn_model, condition, r,
                               loops=o.max_loops, loop_period_s=o.loop_period_s,
                               weights=w, sim_set=CONDITIONS[condition] + _seed_set(r)))
    return out


def closed_loop_sessions(o: SuiteOptions, learned: Mapping[str, Mapping[str, SessionResult]],
                         fkm: Mapping[int, Path]) -> list[Session]:
    """The learned model of every condition with the tracker feedback on.

    ``learned``: condition -> the sessions that learned there (keys ``<traj>-ccminn-r<k>``);
    ``fkm``: repeat -> its forward-model file.
    """
    out = []
    for condition, sessions in learned.items():
        for traj in o.trajectories:
            for r in range(min(o.repeats, o.closed_loop_repeats)):
                res = sessions.get(f"{traj}-ccminn-r{r}")
                if res is None or not res.ok or r not in fkm or not res.weights_final.exists():
                    continue
                out.append(Session(f"{condition}-{traj}-r{r}", "closed-loop", traj, o.ccminn_model,
                                   condition, r, loops=o.closed_loop_loops,
                                   loop_period_s=o.loop_period_s, learning=False,
                                   weights=res.weights_final, stop_after_application=0,
                                   sim_set=CONDITIONS[condition] + _seed_set(r),
                                   closed_loop=True, fkm=fkm[r]))
    return out
