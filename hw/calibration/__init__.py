"""Calibration: fit zero, gain and backlash from measured pairs, and step the axes to measure them."""
