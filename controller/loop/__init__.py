"""The control cycle and everything it calls on every tick: the clock, the cycle's timing and
real-time set-up, the safety filter, the tracker's tip filter, closed-loop feedback.

One thread owns the cycle (``control_loop.ControlLoop``); nothing here blocks, pickles or
allocates per tick.
"""
