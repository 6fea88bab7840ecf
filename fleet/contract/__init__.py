"""The contracts between the parts: the wire (keys, payloads, codec) and the bridge every vehicle implements."""
