"""The robot's runtime: its agent (or a host of agents), where references come from, the formation
book, pacing, liveliness, the zenoh session."""
