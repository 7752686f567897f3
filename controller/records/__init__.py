"""What a run writes and how: the per-tick run log, atomic files (temporary, fsync, rename), and
the figures made from a run."""
