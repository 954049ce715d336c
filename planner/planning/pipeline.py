"""The one in-phantom pipeline: target -> certified insertion -> sweep from its final pose -> plan.

``espin plan`` and ``espin batch`` both call :class:`PhantomPlanner` with a :class:`PlanSettings`,
so a target planned by either gives the same plan document for the same settings::

    PhantomPlanner(phantom, robot, settings, targets)     prepare once: FCL model, SDF over every
        .plan(target) -> PhantomPlan                      target's route, the insertion NLP
            insertion (InsertionPlanner: solve, resample, certify, retry)
            sweep over the wall patch the needle faces    (failure kept in ``sweep_error``)
            plan document (espin.plan/1)

A refused insertion raises InfeasibleError / CertificationError (the reason is the caller's row or
exit code); a refused sweep does not: the certified insertion stands on its own and the caller
decides what to do with ``sweep_error``. The sweep maps two bends to the jet's footprint on the
wall, so a 3-section robot's insertion is planned and its sweep refused (reason
:data:`SWEEP_SECTIONS_REASON`).

The rigid tube's tilt (``PlanSettings.tube_tilt_deg``, i.e. ``InsertionSettings.max_tilt_rad``):
with a tilt allowed, every segment of the plan carries the tube's tilt as the constant knot
columns ``tilt_x_rad``/``tilt_y_rad``, and the phantom block says how far it was allowed to tilt
(``tube_tilt_limit_rad``) and in which patient frame the phantom is (``frame``), so that the
executor can tell the operator how to set it. A plan not allowed to tilt has none of these.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from planner.core.errors import ConfigError, EspinError, InfeasibleError
from planner.model.robot import Robot
from planner.model.tube_tilt import MAX_TUBE_TILT_DEG, TILT_COLUMNS
from planner.plan import Plan, seal
from planner.planning.assemble import assemble_plan
from planner.planning.insertion import InsertionPlanner, InsertionResult, routes_for
from planner.planning.phantom_sweep import DEFAULT_PATCH_MM, WallPatch, auto_patch, sweep_after
from planner.problems.insertion import InsertionSettings
from planner.problems.sweep import SweepSettings
from planner.world.airway.patient_frame import patient_frame
from planner.world.airway.plausibility import GateSettings
from planner.world.targets import ResolvedTarget


def insertion_settings(margin_mm: float | None = None, tube_tilt_deg: float = 0.0, **changes) -> InsertionSettings:
    """InsertionSettings with a user's margin: the comfort band (where the objective starts pushing
    the body off the wall) is kept at least 0.5 mm above the margin; ``tube_tilt_deg``: how far the
    rigid tube may pivot about the entry point (0: on the entry axis). ``changes``: other fields."""
    base = InsertionSettings()
    if not (isinstance(tube_tilt_deg, (int, float)) and 0.0 <= tube_tilt_deg <= MAX_TUBE_TILT_DEG):
        raise ConfigError(f"--tube-tilt-deg {tube_tilt_deg!r}: the tube may tilt 0 to {MAX_TUBE_TILT_DEG:g}° about "
                          "the entry point")
    if tube_tilt_deg:
        changes = {"max_tilt_rad": math.radians(tube_tilt_deg), **changes}
    if margin_mm is not None and margin_mm != base.margin_mm:
        changes = {"margin_mm": margin_mm, "comfort_mm": max(base.comfort_mm, margin_mm + 0.5), **changes}
    return replace(base, **changes) if changes else base


@dataclass(frozen=True)
class PlanSettings:
    """What planning one target in a phantom is asked (the same type for plan, batch and design)."""

    insertion: InsertionSettings = field(default_factory=InsertionSettings)
    """The insertion problem (margin, knots, roll, ...)."""
    sweep: SweepSettings | None = field(default_factory=SweepSettings)
    """The sweep after the insertion (mode, speed, loops, ...); None plans the insertion alone. Its
    ellipse, plane, start pose and standoff are replaced from the wall patch and the final pose."""
    patch_a_mm: float = DEFAULT_PATCH_MM[0]
    """Semi-axis of the swept wall patch along its u axis, mm (0: the jet's spot radius there)."""
    patch_b_mm: float = DEFAULT_PATCH_MM[1]
    """Semi-axis of the swept wall patch along v, mm (0: the jet's spot radius there)."""
    patch: str = "auto"
    """'auto': the wall patch the needle faces at the end of the insertion; else a sidecar target name."""

    @property
    def tube_tilt_deg(self) -> float:
        """How far the rigid tube may pivot about the entry point, deg (the insertion's ``max_tilt_rad``)."""
        return math.degrees(self.insertion.max_tilt_rad)


@dataclass
class PhantomPlan:
    """One target planned in a phantom."""

    target: ResolvedTarget
    insertion: InsertionResult
    """The certified insertion (segment, certificate, metrics, solver)."""
    sweep: object | None
    """The certified PhantomSweep, or None (not asked for, or refused: see ``sweep_error``)."""
    patch: WallPatch | None
    """The wall patch swept (None without a sweep)."""
    sweep_error: EspinError | None
    """Why the sweep was refused (None when it was planned or not asked for)."""
    plan: Plan
    """The espin.plan/1 document: the insertion, then the sweep when there is one."""
    sweep_time_s: float | None = None
    """Time spent on the sweep, s (None without a sweep)."""
    timings: dict = field(default_factory=dict)
    """Where this plan's time went, s: final_pose_s, nlp_s, certify_s, segment_s (the insertion,
    :attr:`InsertionResult.solver` ``timings``), sweep_s, assemble_s."""


SWEEP_SECTIONS_REASON = "sections"
"""The sweep's refusal of a robot that is not 2-section (the sweep problem is written for two bends)."""


def check_sweepable(robot: Robot) -> None:
    """InfeasibleError (reason :data:`SWEEP_SECTIONS_REASON`) unless the sweep can be planned for ``robot``."""
    if robot.n_sections != 2:
        raise InfeasibleError(f"the sweep plans 2-section robots (two bends to the jet's footprint on the wall) and "
                              f"this robot has {robot.n_sections}; plan the insertion alone (espin plan --no-sweep, "
                              "espin batch --sweep none)",
                              reason=SWEEP_SECTIONS_REASON)


def aim_at_patch(phantom, target: ResolvedTarget, name: str) -> ResolvedTarget:
    """``target`` with its final needle direction pointed at the sidecar wall patch ``name``."""
    if name not in (phantom.targets or {}):
        raise ConfigError(f"--patch {name!r} is not a sidecar target of {phantom.path.name}; known: "
                          f"{', '.join(sorted(phantom.targets or {})) or 'none'}; or use --patch auto")
    d = np.asarray(phantom.targets[name]["point_mm"], float) - target.point_mm
    return replace(target, direction=d / np.linalg.norm(d), patch=phantom.targets[name])


def record_tilt(plan: Plan, tilt_rad, limit_rad: float, frame: str | None) -> None:
    """Write the tube's tilt into ``plan`` (in place): the constant ``tilt_x_rad``/``tilt_y_rad``
    columns on every segment that lacks them (the insertion has them already), the limit it was
    planned with and the patient frame (LPS/RAS; none when the mesh does not say) in the phantom
    block."""
    for seg in plan.segments:
        n = len(seg)
        for name, value in zip(TILT_COLUMNS, tilt_rad, strict=True):
            seg.knots.setdefault(name, np.full(n, float(value)))
    plan.phantom = {**plan.phantom, "tube_tilt_limit_rad": float(limit_rad), **({"frame": str(frame)} if frame else {})}


def refuse_tube_outside_entry(phantom, target: ResolvedTarget, result: InsertionResult) -> None:
    """InfeasibleError (reason ``tube_outside_entry``) when the certified insertion to a target in a
    bronchus ends with the rigid tube's end (the base) still outside the entry (depth < 0) and the
    tree's trachea, from the entry to the carina, is shorter than the plausibility gate's least
    (:class:`~planner.world.airway.plausibility.GateSettings`): the bending sections alone reached a
    'bronchus' that no real trachea leads to, so the tree is rooted wrong and this is no plan into
    it. Beyond a trachea of plausible length, a robot longer than it may reach a main bronchus with
    the tube still outside the entry (a design with 35 mm sections is 100 mm long; a short real
    trachea 72 mm): that is a plan."""
    depth = float(result.metrics["depth_mm"])
    if depth >= 0.0:
        return
    tree = phantom.tree
    if target.branch not in tree.names() or tree.branch(target.branch).parent is None:
        return  # a goal in the trachea itself may be reached from outside the entry
    if tree.branches[0].length_mm >= GateSettings().min_trachea_mm:
        return
    raise InfeasibleError(
        f"target {target.name}: the insertion reaches it with the rigid tube's end {-depth:.1f} mm outside the entry "
        f"(the tube never enters), so {target.branch} is not beyond a trachea; the tree is rooted wrong: check it "
        "with `espin phantom info` and give the entry with --entry=X,Y,Z (mm)",
        reason="tube_outside_entry", depth_mm=depth)


class PhantomPlanner:
    """Plans targets in one phantom. Build once with every target it will be asked (the smooth
    SDF must cover their routes); call :meth:`plan` per target."""

    def __init__(self, phantom, robot: Robot, settings: PlanSettings, targets: list[ResolvedTarget],
                 display_path: str = ""):
        self.phantom = phantom
        self.robot = robot
        self.settings = settings
        self.display_path = display_path
        self.insertion_planner = InsertionPlanner(phantom, robot, settings.insertion, routes=routes_for(targets))

    @property
    def prepare_time_s(self) -> float:
        """Time the preparation took (collision model, SDF, NLP), s."""
        return self.insertion_planner.prepare_time_s

    @property
    def prepare_timings(self) -> dict:
        """Where the preparation's time went, s: collision_s, sdf_s, tube_free_s, problem_s."""
        return dict(self.insertion_planner.timings)

    def plan(self, target: ResolvedTarget) -> PhantomPlan:
        """The certified insertion to ``target`` and the sweep after it, as one plan document.
        InfeasibleError / CertificationError when the insertion is refused."""
        result = self.insertion_planner.plan(target)
        refuse_tube_outside_entry(self.phantom, target, result)
        timings = dict(result.solver.get("timings", {}))
        sweep = patch = error = None
        sweep_time = None
        if self.settings.sweep is not None:
            t0 = time.perf_counter()
            try:
                sweep, patch = self._sweep(result)
            except EspinError as e:  # the sweep is the second question: its refusal keeps the insertion
                error = e
            sweep_time = timings["sweep_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        plan = assemble_plan(self.robot, self.phantom, self.insertion_planner, target, result, sweep, patch,
                             self.display_path)
        if result.solution.tilt_rad is not None:
            # the patient's words for the tilt only when the frame is known: declared (a header or
            # sidecar) or decided from the anatomy; an assumed frame gives none
            known = patient_frame(self.phantom).known
            record_tilt(plan, result.solution.tilt_rad, self.settings.insertion.max_tilt_rad, known)
            seal(plan)  # the tilt columns and limit are part of what the certificate vouches for
        timings["assemble_s"] = time.perf_counter() - t0
        return PhantomPlan(target, result, sweep, patch, error, plan, sweep_time, timings)

    def _sweep(self, result: InsertionResult):
        check_sweepable(self.robot)
        st = self.settings
        a, b = st.patch_a_mm, st.patch_b_mm
        if st.patch == "auto":
            patch = auto_patch(self.phantom, self.insertion_planner.kin, result.segment, a, b)
        else:
            patch = WallPatch.from_target(self.phantom, st.patch, a, b)
        sweep = sweep_after(self.robot, self.phantom, self.insertion_planner, result, patch, st.sweep)
        return sweep, sweep.patch or patch  # the patch as swept (a spot-sized default has its size then)
