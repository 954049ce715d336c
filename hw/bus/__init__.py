"""The wire and the bus: Dynamixel Protocol 1.0 / 2.0 packets, the pyserial transport, and the
servo facts of each model (tick range, control tables) read from ``planner/data/servos/``."""
