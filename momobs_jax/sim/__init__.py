"""Simulation: the closed loop with exact ground truth, noise, friction, reference profiles and
the named scenarios that studies and tuning share.
"""
