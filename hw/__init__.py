"""espin hardware: the rig of two MX-28 section servos, the insertion stage (a third MX-28), the
high-voltage output, and the executor that runs a plan on them.

Modules, from the wire up (each imports only those above it, and from planner only core, model
and plan):

- ``errors``       what hw raises (port, bus, limit, aborted run)
- ``dynamixel``    Protocol 1.0 / 2.0 packets; ``mx28``: the control tables, multi-turn, load
- ``bus``          pyserial transport, with the baud/protocol probe
- ``servo_model``  emulated MX-28s (registers, motion, multi-turn, load, faults, answers);
  ``board_model``: the espin sketch's HV output device; ``emulator``: all of it on a pty
- ``stage``, ``hv`` the insertion stage and the high voltage in rig.toml; ``rig``: rig.toml;
  ``calibrate``: fit zero, gain and backlash from measured pairs; ``calibrate_step``: step the
  axes and ask for the measurements
- ``setpoints``    plan -> checked setpoints, interpolated in time; ``phases``: segments cut at
  their jet changes, and the retraction; ``follow``: the bends' progress at the measured depth
- ``runlog``       the JSON-lines run log; ``progress``: the live line on a terminal
- ``axes``, ``connect``, ``monitor``, ``cycle``   the servos of a run, bringing them up, the
  read-back and its faults, one bus cycle
- ``operator``, ``jet_switch``, ``stream``, ``safestop``, ``sim``, ``executor``   prompts, the
  HV at the jet phases, the motions, the safe stop, sim runs with the tube in, the whole run
"""
