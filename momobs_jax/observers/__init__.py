"""The observers: gains, inputs and estimates, the switching nonlinearities, the first-order
and sliding-mode steps (explicit and implicit), the rollout and the fused statistics kernel.
"""
