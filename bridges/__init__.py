"""Bridges between an agent and its vehicle: one small contract, one module per kind."""
