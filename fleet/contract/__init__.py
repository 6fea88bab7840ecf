"""The contracts between the parts: the wire (keys, payloads, codec), the bridge every vehicle implements,
and the TCP connects by which our processes find each other (`tcp`)."""
