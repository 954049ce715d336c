"""The espin version, recorded in every plan file."""

__version__ = "0.1.0"
