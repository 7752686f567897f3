"""Online learning (Duan et al. 2025, sec. 2.3): the data cache pool the loop fills, the quality
monitor, excitation, and the learner process that updates the network with FTRL.

The learner's one door: the pool goes in (``cache_pool``), weights come out (``weight_share``).
"""
