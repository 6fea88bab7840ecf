"""Seeing a fleet: recordings and their reader, replay, plots, the live view and the scene they draw."""
