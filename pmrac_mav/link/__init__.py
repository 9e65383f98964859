"""The neutral link layer: everything the companion and the SITL need to talk to an autopilot.

Both sides import from here (URLs, the MAVLink codec and dialect set-up, tlog,
PX4 mode/command constants); neither imports the other.
"""
