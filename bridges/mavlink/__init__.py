"""The MAVLink bridge (ArduPilot Rover in GUIDED): pymavlink lives in this package only.

`bridge.MavlinkBridge` is the bridge; `signing` needs no pymavlink, so importing it (the config
does, to find the signing key) does not load the bridge.
"""
