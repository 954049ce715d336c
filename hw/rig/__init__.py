"""The rig and its parts: ``rig.toml`` (bend servos, insertion stage, high voltage), the axes of a
run, and the jet switch on the espin board."""
