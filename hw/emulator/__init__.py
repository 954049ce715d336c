"""The emulated rig: Dynamixel servos and the espin board on a pseudo-terminal, answering as the
model they emulate (``python -m hw.emulator`` serves one)."""
