"""The paper's results (Duan et al. 2025, Tables 2-5), keyed as this package's results are.

Column names in snake case: ``frmvdpe_pct`` (first learning loop's RMVDPE), ``lrmvdpe_pct``
(last learning loop's), ``reduction_pct``, ``mvdpe_mm`` / ``rmvdpe_pct`` / ``maxvdpe_mm`` /
``rmaxvdpe_pct`` (the open-loop run after learning), ``f*`` / ``l*`` (first and last learning
loop, Tables 4-5). The robot is 200 mm long in the paper and in the shipped rig.
"""

from __future__ import annotations

__all__ = ["PAPER", "PAPER_MEAN_MVDPE_MM"]

_T2 = {  # Table 2, free space
    "circle": {"ccminn": dict(frmvdpe_pct=9.27, lrmvdpe_pct=0.57, reduction_pct=93.85,
                              mvdpe_mm=1.35, rmvdpe_pct=0.67, maxvdpe_mm=3.42, rmaxvdpe_pct=1.71),
               "fnn": dict(frmvdpe_pct=50.07, lrmvdpe_pct=50.11)},
    "rectangle": {"ccminn": dict(frmvdpe_pct=11.40, lrmvdpe_pct=0.94, reduction_pct=91.75,
                                 mvdpe_mm=1.50, rmvdpe_pct=0.75, maxvdpe_mm=4.20,
                                 rmaxvdpe_pct=2.10),
                  "fnn": dict(frmvdpe_pct=51.49, lrmvdpe_pct=51.53)},
    "triangle": {"ccminn": dict(frmvdpe_pct=9.47, lrmvdpe_pct=0.69, reduction_pct=92.71,
                                mvdpe_mm=1.36, rmvdpe_pct=0.68, maxvdpe_mm=4.80,
                                rmaxvdpe_pct=2.40),
                 "fnn": dict(frmvdpe_pct=42.33, lrmvdpe_pct=42.36)},
}

_T3 = {  # Table 3, transfer (trained on -> run on)
    "circle->rectangle": dict(mvdpe_mm=1.65, rmvdpe_pct=0.82, maxvdpe_mm=4.99, rmaxvdpe_pct=2.50),
    "circle->triangle": dict(mvdpe_mm=1.46, rmvdpe_pct=0.73, maxvdpe_mm=3.97, rmaxvdpe_pct=1.98),
    "rectangle->circle": dict(mvdpe_mm=1.12, rmvdpe_pct=0.56, maxvdpe_mm=2.66, rmaxvdpe_pct=1.33),
    "rectangle->triangle": dict(mvdpe_mm=1.71, rmvdpe_pct=0.85, maxvdpe_mm=4.17,
                                rmaxvdpe_pct=2.08),
    "triangle->circle": dict(mvdpe_mm=1.35, rmvdpe_pct=0.67, maxvdpe_mm=3.12, rmaxvdpe_pct=1.56),
    "triangle->rectangle": dict(mvdpe_mm=1.68, rmvdpe_pct=0.84, maxvdpe_mm=5.29,
                                rmaxvdpe_pct=2.64),
}


def _load_row(f: float, fr: float, fmax: float, frmax: float, lm: float, lr: float,
              lmax: float, lrmax: float, red: float) -> dict[str, float]:
    return dict(fmvdpe_mm=f, frmvdpe_pct=fr, fmaxvdpe_mm=fmax, frmaxvdpe_pct=frmax,
                lmvdpe_mm=lm, lrmvdpe_pct=lr, lmaxvdpe_mm=lmax, lrmaxvdpe_pct=lrmax,
                reduction_pct=red)


_T4 = {  # Table 4, constant load (50 g hanging)
    "circle": _load_row(14.22, 7.11, 16.15, 8.07, 1.17, 0.58, 2.91, 1.46, 91.8),
    "rectangle": _load_row(13.68, 6.84, 18.58, 9.29, 1.64, 0.82, 3.67, 1.84, 88.00),
    "triangle": _load_row(15.05, 7.52, 17.56, 8.78, 1.34, 0.67, 3.67, 1.83, 91.9),
}
_T5 = {  # Table 5, variable load (50 g through a fixed pulley)
    "circle": _load_row(14.26, 7.13, 16.58, 8.29, 1.14, 0.57, 2.77, 1.39, 91.99),
    "rectangle": _load_row(13.64, 6.82, 16.72, 8.36, 1.63, 0.81, 4.03, 2.01, 88.06),
    "triangle": _load_row(13.83, 6.92, 17.03, 8.52, 1.64, 0.82, 3.68, 1.84, 88.14),
}

#: the paper's figures, keyed like :func:`tdcr.experiments.tables.results`
PAPER: dict[str, dict] = {"free_space": _T2, "transfer": _T3, "constant_load": _T4,
                          "variable_load": _T5}
#: the paper's "mean value on three trajectories" MVDPE after learning (mm), as issue 7 quotes
PAPER_MEAN_MVDPE_MM = {"free_space": 1.40, "constant_load": 1.38, "variable_load": 1.48}
