"""Prescribed-time safety filters for robot manipulators, as Drake systems."""

__version__ = "0.1.0"
