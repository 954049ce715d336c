"""espin planner: robot model, phantoms, collision, insertion and sweep planning, plans."""

__version__ = "0.1.0"
