"""Flexible hierarchical formations of unicycle robots over Zenoh."""
