"""Scenes for simulation: the robot plus things it can touch (an edit of ``robots/edit.py``,
kept here under its old import path)."""

from momobs_jax.robots.edit import with_obstacle

__all__ = ["with_obstacle"]
