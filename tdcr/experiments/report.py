"""The markdown report: each of our figures beside the paper's (Tables 2-5), the goals, figures.

A cell reads ``ours (paper)``: ours the mean over the repeats, the paper's in brackets where it
reports one; ``-`` where there is no value (e.g. no open-loop run after a learning that never
reached the threshold, as for the paper's FNN). Every MVDPE / MaxVDPE column in mm has its
"true" column right after it, the tracker's figure first: the same figure on the simulator's
true tip (``tables.TRUE_OF``); ``n/a`` where the tracker figure has no true one (no truth
log joined).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from tdcr.experiments.paper import PAPER, PAPER_MEAN_MVDPE_MM
from tdcr.experiments.tables import TRACKER_OF, TRUE_OF, with_true

__all__ = ["goals", "render_report"]

_HEAD = {"frmvdpe_pct": "FRMVDPE %", "lrmvdpe_pct": "LRMVDPE %", "reduction_pct": "reduction %",
         "mvdpe_mm": "MVDPE mm", "rmvdpe_pct": "RMVDPE %", "maxvdpe_mm": "MaxVDPE mm",
         "rmaxvdpe_pct": "RMaxVDPE %", "fmvdpe_mm": "FMVDPE mm", "fmaxvdpe_mm": "FMaxVDPE mm",
         "frmaxvdpe_pct": "FRMaxVDPE %", "lmvdpe_mm": "LMVDPE mm", "lmaxvdpe_mm": "LMaxVDPE mm",
         "lrmaxvdpe_pct": "LRMaxVDPE %", "loops_to_threshold": "loops to 1 %",
         "fmvdpe_path_mm": "loop 1 on the path mm",
         "feedforward_mvdpe_mm": "feed-forward MVDPE mm", "first_loop_mvdpe_mm":
         "closed loop, loop 1 MVDPE mm", "feedforward_maxvdpe_mm": "feed-forward MaxVDPE mm"}
_HEAD.update({t: "true " + _HEAD[c] for c, t in TRUE_OF.items() if c in _HEAD})
FREE = with_true(("frmvdpe_pct", "lrmvdpe_pct", "lmvdpe_mm", "reduction_pct", "mvdpe_mm",
                  "rmvdpe_pct", "maxvdpe_mm", "rmaxvdpe_pct", "loops_to_threshold"))
TRANSFER = with_true(("mvdpe_mm", "rmvdpe_pct", "maxvdpe_mm", "rmaxvdpe_pct"))
LOAD = with_true(("fmvdpe_mm", "frmvdpe_pct", "fmaxvdpe_mm", "frmaxvdpe_pct", "lmvdpe_mm",
                  "lrmvdpe_pct", "lmaxvdpe_mm", "lrmaxvdpe_pct", "reduction_pct", "mvdpe_mm",
                  "loops_to_threshold", "fmvdpe_path_mm"))
CLOSED = with_true(("feedforward_mvdpe_mm", "first_loop_mvdpe_mm", "mvdpe_mm", "maxvdpe_mm"))


def _num(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, int):
        return str(v)
    return f"{v:.2f}"


def _finite(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and not math.isfinite(v))


def _cell(ours: Mapping[str, Any] | None, paper: Mapping[str, Any] | None, col: str) -> str:
    ours = ours or {}
    if col in TRACKER_OF and _finite(ours.get(TRACKER_OF[col])) and not _finite(ours.get(col)):
        return "n/a"  # a tracker figure without its truth (no truth log joined)
    text = _num(ours.get(col))
    if paper and col in paper:
        text += f" ({_num(paper[col])})"
    return text


def _table(first: Sequence[str], cols: Sequence[str], rows: Sequence[tuple[Sequence[str],
           Mapping[str, Any] | None, Mapping[str, Any] | None]]) -> list[str]:
    head = [*first, *(_HEAD[c] for c in cols)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for labels, ours, paper in rows:
        lines.append("| " + " | ".join([*labels, *(_cell(ours, paper, c) for c in cols)]) + " |")
    return lines


def goals(results: Mapping[str, Any], threshold_loops: int = 5) -> list[dict[str, Any]]:
    """Issue 7's goals against what was measured: goal, measured, met."""
    means = results.get("means", {})
    out: list[dict[str, Any]] = []
    # the paper's own measure after learning: the open-loop run in free space (Table 2), the
    # last learning loop under load (Tables 4-5)
    for key, col in (("free_space", "mvdpe_mm"), ("constant_load", "lmvdpe_mm"),
                     ("variable_load", "lmvdpe_mm")):
        m = means.get(key, {})
        m = m.get("ccminn", m) if key == "free_space" else m
        v = m.get(col)
        if key in results:
            out.append({"goal": f"{key}: mean {col} after learning <= 1.0 mm "
                                f"(paper {PAPER_MEAN_MVDPE_MM[key]:.2f})",
                        "measured": v, "true": m.get(TRUE_OF[col]),
                        "met": v is not None and v <= 1.0})
    for key in ("free_space", "constant_load", "variable_load"):
        if key not in results:
            continue
        cells = [c.get("ccminn", c) for c in results[key].values()]
        worst = [c.get("loops_to_threshold_max") for c in cells]
        reached = all(w is not None for w in worst)
        v = max(w for w in worst if w is not None) if any(w is not None for w in worst) \
            else None
        out.append({"goal": f"{key}: 1 % threshold within {threshold_loops} loops (every "
                            "trajectory and repeat)",
                    "measured": v, "met": reached and v is not None and v <= threshold_loops})
    if "closed_loop" in results:
        for cond, m in means.get("closed_loop", {}).items():
            v = m.get("mvdpe_mm")
            out.append({"goal": f"closed loop, {cond}: mean MVDPE <= 0.5 mm", "measured": v,
                        "true": m.get("true_mvdpe_mm"), "met": v is not None and v <= 0.5})
    if "wall_s" in results:
        out.append({"goal": "whole suite under 20 minutes", "measured": results["wall_s"] / 60,
                    "met": results["wall_s"] <= 1200.0})
    return out


def _true_text(goal: Mapping[str, Any]) -> str:
    """A goal's true figure: ``-`` where the goal has none (loops, wall time)."""
    if "true" not in goal:
        return "-"
    return _num(goal["true"]) if _finite(goal["true"]) or not _finite(goal["measured"]) \
        else "n/a"


def render_report(results: Mapping[str, Any], figures: Sequence[str]) -> str:
    """report.md of a suite's results (``figures``: file names under ``figures/``)."""
    o = results.get("options", {})
    lines = ["# Experiments on the simulated rig (Duan et al. 2025, sec. 3)", "",
             f"Run through the real stack: `tdcr sim --lockstep`, `tdcr run` and its learner as "
             f"separate processes. {o.get('repeats')} repeats per trajectory, "
             f"{o.get('loop_period_s')} s per loop (100 points), at most {o.get('max_loops')} "
             f"learning loops (FNN: {o.get('fnn_loops')}, as in the paper). Errors are the "
             "quality monitor's: x-y distance between each desired point and the filtered "
             "tracker measurement at its time, mean over the repeats; the paper's figure in "
             "brackets. Each \"true\" column beside one is the same figure on the simulator's "
             "true tip (frame B, its truth log joined after the run; the controller never "
             "sees it), n/a where no truth log could be joined. Wall time: "
             f"{results.get('wall_s', math.nan) / 60:.1f} min.", ""]
    failed = results.get("failed_sessions") or {}
    if failed:
        lines += ["**Sessions that did not complete normally** (their measurements are kept):",
                  ""]
        lines += [f"- {exp}/{k}: {why}" for exp, group in failed.items()
                  for k, why in group.items()]
        lines.append("")
    untrue = results.get("truth_not_joined") or {}
    if untrue:
        lines += ["**Sessions without true figures** (n/a in the tables):", ""]
        lines += [f"- {exp}/{k}: {why}" for exp, group in untrue.items()
                  for k, why in group.items()]
        lines.append("")
    lines += ["## Goals", "", "Met or not by the tracker's figure (the paper's measure); "
              "the true one beside it.", "",
              "| goal | measured (tracker) | true | met |", "|---|---|---|---|"]
    lines += [f"| {g['goal']} | {_num(g['measured'])} | {_true_text(g)} | "
              f"{'yes' if g['met'] else 'NO'} |" for g in goals(results)]
    lines.append("")
    means = results.get("means", {})
    if "free_space" in results:
        rows = []
        for traj, models in results["free_space"].items():
            for model, cell in models.items():
                rows.append(([traj, model], cell, PAPER["free_space"].get(traj, {}).get(model)))
        for model in ("ccminn", "fnn"):
            rows.append((["mean", model], means.get("free_space", {}).get(model), None))
        lines += ["## Free space (Table 2)", "", *_table(["trajectory", "model"], FREE, rows),
                  ""]
    if "transfer" in results:
        rows = [([k.split("->")[0], k.split("->")[1]], cell, PAPER["transfer"].get(k))
                for k, cell in results["transfer"].items()]
        rows += [([src, "mean"], m, None) for src, m in means.get("transfer", {}).items()]
        lines += ["## Transfer (Table 3)", "", *_table(["trained on", "run on"], TRANSFER, rows),
                  ""]
    for key, title in (("constant_load", "Constant load, 50 g hanging (Table 4)"),
                       ("variable_load", "Variable load, 50 g through a pulley (Table 5)")):
        if key in results:
            rows = [([traj], cell, PAPER[key].get(traj)) for traj, cell in results[key].items()]
            rows.append((["mean"], means.get(key), None))
            lines += [f"## {title}", "", "MVDPE mm: the open-loop run after learning. F...: the "
                      "first loop's model miss, the tip against the setpoint the model was "
                      "given (the excitation moves loop 1's setpoints off the path); loop 1 on "
                      "the path: its tip against the path.", "",
                      *_table(["trajectory"], LOAD, rows), ""]
    if "closed_loop" in results:
        rows = [([traj, cond.replace("_", " ")], cell, None)
                for traj, conds in results["closed_loop"].items() for cond, cell in conds.items()]
        rows += [(["mean", cond.replace("_", " ")], m, None)
                 for cond, m in means.get("closed_loop", {}).items()]
        lines += ["## Closed loop (beyond the paper)", "",
                  "The learned CCMINN of each condition with tracker feedback through the "
                  "learned forward model's Jacobian; MVDPE of the last loop, beside the same "
                  "model's pure feed-forward open-loop run.", "",
                  *_table(["trajectory", "condition"], CLOSED, rows), ""]
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{name}](figures/{name})" for name in figures]
        lines.append("")
    return "\n".join(lines)
