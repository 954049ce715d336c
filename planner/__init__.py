"""espin planner: the layers, each importing only those above it in this list.

core (errors, files, settings, cache, hashing, CasADi helpers) -> model (robot, kinematics,
actuation, body, jet, deposition, limits) -> world (meshes, airway tree, collision, SDF,
certification) -> problems (the CasADi problems) -> planning (target to certified plan) ->
batch / figures -> cli. ``plan.py`` (the plan-file contract) imports only core.
"""

from planner.core.version import __version__

__all__ = ["__version__"]
