"""The bottom layer, imported by every other: user errors and exit codes, whole-file writes and
output folders, settings files, the disk cache, content hashes, CasADi helpers, tolerances, the
version."""
