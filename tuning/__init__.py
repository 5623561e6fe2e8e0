"""Gain tuning for momobs-jax (built on the library, never imported by it)."""
