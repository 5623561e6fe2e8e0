"""The robot: its dynamics on MJX, loading MJCF/URDF, the bundled models, model edits
(obstacles, inertia errors) and estimation from measured signals (eq. 9, the wrench).
"""
