"""espin hardware: Dynamixel protocol, serial transport, MX-28 emulator, rig config, executor."""
