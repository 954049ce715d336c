"""espin planner, in layers; each imports only the layers its line names (tests/test_architecture.py
holds this):

- core (errors, files, settings, cache, hashing, CasADi helpers): nothing else.
- plan (``plan.py``, the plan-file contract): core.
- model (robot, kinematics, actuation, body, jet, deposition, limits): core, plan.
- world (meshes, airway tree, collision, SDF, certification): core, model.
- problems (the CasADi problems): core, model; not world, whose results planning hands them.
- planning (target to certified plan): core, plan, model, world, problems.
- figures: those and planning; batch: those and figures; cli: every layer and ``hw``.
"""

from planner.core.version import __version__

__all__ = ["__version__"]
