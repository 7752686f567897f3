"""The paper's experiments (Duan et al. 2025, Tables 2-5, Figs. 6-9) on the simulated rig.

``tdcr experiment NAME|all`` (:mod:`tdcr.experiments.cli`); the protocol
(:mod:`.protocol`), one session of the real stack (:mod:`.sessions`), the suite
(:mod:`.suite`), the tables (:mod:`.tables`), the paper's numbers (:mod:`.paper`), the
figures (:mod:`.figures`) and the markdown report (:mod:`.report`). See docs/experiments.md.
"""
