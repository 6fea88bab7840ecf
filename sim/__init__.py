"""Simulated vehicles: the unicycle model, the one-process fleet and the SITL rover."""
