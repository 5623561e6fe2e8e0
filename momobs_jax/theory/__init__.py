"""Theory: Theorem 1 (consistent and printed forms), numerical certificates, gain design
helpers and the discrete-time stability of the Euler steps.
"""
