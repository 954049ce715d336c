"""espin hardware: the rig of two section servos (MX-28), the insertion stage (a third), the
high-voltage output, and the executor that runs a plan on them.

Rooms, from the wire up (each imports only the rooms above it, and from planner only core, model
and plan; tests/test_architecture.py holds this):

- ``errors``        what hw raises (port, bus, limit, aborted run)
- ``bus/``          ``dynamixel``: Protocol 1.0 / 2.0 packets; ``bus``: the pyserial transport
  with the baud/protocol probe; ``servo_facts``: the servo model's control tables, speed units,
  multi-turn and load encodings (the facts are data: ``planner/data/servos/<model>.toml``)
- ``rig/``          ``rig``: rig.toml; ``stage``, ``hv``: the insertion stage and the high voltage in
  it; ``axes``: the servos of a run; ``jet_switch``: the HV at the jet phases
- ``emulator/``     ``emulated_servo``: servos of a model (registers, motion, multi-turn, load,
  faults, answers); ``emulated_board``: the espin sketch's HV output device; ``emulator``: all of
  it on a pty (``python -m hw.emulator``); ``sim``: an emulated rig with the tube already in
- ``run/``          ``setpoints``: plan -> checked setpoints, interpolated in time; ``phases``:
  segments cut at their jet changes, and the retraction; ``follow``: the bends' progress at the
  measured depth; ``connect``: bringing the servos up; ``monitor``: the read-back and its faults;
  ``cycle``: one bus cycle; ``stream``: the motions; ``safestop``; ``operator``: prompts;
  ``runlog``: the JSON-lines run log; ``progress``: the live line; ``executor``: the whole run
  (it starts the emulator only for ``--port sim``)
- ``calibration/``  ``calibrate``: fit zero, gain and backlash from measured pairs;
  ``calibrate_step``: step the axes and ask for the measurements
- ``firmware/``     the OpenCM sketch
"""
