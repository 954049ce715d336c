"""espin hardware: the rig of two MX-28 servos, and the executor that streams a plan to it.

Modules, from the wire up (each imports only those above it, and from planner only core, model
and plan):

- ``errors``       what hw raises (port, bus, limit, aborted run)
- ``dynamixel``    Protocol 1.0 / 2.0 packets; ``mx28``: the control tables
- ``bus``          pyserial transport, with the baud/protocol probe
- ``servo_model``  emulated MX-28s (registers, motion, faults, answers); ``emulator``: on a pty
- ``rig``          rig.toml; ``calibrate``: fit zero, gain and backlash from measured pairs
- ``setpoints``    plan -> checked setpoints; ``runlog``: the JSON-lines run log
- ``connect``, ``monitor``, ``executor``   bring the servos up, watch each cycle, run the plan
"""
