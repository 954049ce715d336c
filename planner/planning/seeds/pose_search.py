"""The final pose searched at a stated resolution: a clear pose, or the proof that none exists.

The final-pose library (:mod:`planner.problems.final_pose_library`) samples the poses whose tip is
exactly on the target; when none of its samples is clear, the target was refused as
``no_clear_pose`` on a sample. Here the final pose's parameters are searched on the push search's
lattice (:mod:`planner.planning.seeds.push_search`): every roll of its grid (and the library's), every
tilt of its grid when the tube may tilt, bends every ``bend_step_deg``, base depths on its layers. A
pose is a goal state of that lattice; it is tested with the same two tests:

- a **clear** goal state (the tip within the tolerance, the body certifiably clear over half a
  cell) is a final pose found: it starts the insertion NLP, and the push search looks for a way to it;
- when no goal state within the widened tolerance (the tolerance plus a layer and a cell of the tip's
  lever) is even **possible** (every sampled body point ``margin`` clear by the smooth SDF), no final
  pose at that resolution clears the wall: the refusal, with the digest of every goal layer's
  possible set (the certificate :mod:`planner.planning.refusal` re-checks).

Poses possible but none clear are "tight": the answer is left to the push search and the NLP.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass

import numpy as np

from planner.planning.seeds.push_search import (
    PushSearch,
    SDFValues,
    _Question,
    _Run,
    bend_grid,
)
from planner.problems.insertion import InsertionTarget, Scene


@dataclass
class PoseOutcome:
    """``status`` 'clear' (``q`` (4,) the clearest clear pose, ``tilt_rad`` its tube's tilt), 'tight'
    or 'refused'; the resolution, the digest of the goal layers' possible sets, the counts."""

    status: str
    q: np.ndarray | None
    tilt_rad: tuple[float, float]
    resolution: dict
    frontier_sha256: str
    orientations: int
    states: int
    time_s: float
    bounds_mm: dict


def search_final_pose(search: PushSearch, scene: Scene, target: InsertionTarget, margin_mm: float | None = None,
                      library_rolls=()) -> PoseOutcome:
    """Every goal state of ``search``'s lattice at its ``bend_step_deg``, for every orientation: the
    clearest clear one, or the proof that none is possible (module docstring)."""
    t0 = time.perf_counter()
    ins = search.insertion
    margin = ins.margin_mm if margin_mm is None else float(margin_mm)
    q = _Question(scene, target, margin, ins.tip_tolerance_mm, -search.robot.total_length_mm - ins.start_clearance_mm,
                  min(float(scene.tube_free_depth_mm), 1e4), SDFValues(scene.clearance_fn))
    run = _Run(search, q, t0)
    h = math.radians(search.settings.bend_step_deg)
    g = bend_grid(search.robot, search.settings.body_step_mm, search.settings.bend_step_deg)
    dd = search.depth_step_mm(h)
    digest = hashlib.sha256()
    best, possible_any = None, False
    for o in search.orientations(scene, library_rolls):
        fr = run.frame(o, g)
        top = int(math.floor((fr.dmax_mm - q.d0_mm) / dd + 1e-9))
        along = fr.rot_tip @ fr.axis
        zt = float((target.point_mm - fr.origin) @ fr.axis)
        reach = q.tol_mm + run.loose_extra(h)
        k_hi = min(top, int(math.floor((zt - along.min() + reach - q.d0_mm) / dd)))
        k_lo = max(0, int(math.ceil((zt - along.max() - reach - q.d0_mm) / dd)))
        digest.update(repr((round(o.roll_rad, 12), tuple(round(t, 12) for t in o.tilt_rad), k_lo, k_hi)).encode())
        run.orientations += 1
        for k in range(k_lo, k_hi + 1):
            d = q.d0_mm + k * dd
            strict, loose = run.goals(fr, h, d)
            idx = np.argwhere(loose)
            if not len(idx):
                continue
            possible, clear = run.classify(fr, h, d, idx)
            digest.update(k.to_bytes(4, "little") + np.packbits(possible).tobytes())
            possible_any = possible_any or bool(possible.any())
            ok = strict[idx[:, 0], idx[:, 1]] & (clear >= 0)
            if ok.any():
                i = int(np.argmax(np.where(ok, clear, -np.inf)))
                if best is None or clear[i] > best[0]:
                    a, b = idx[i]
                    best = (float(clear[i]), np.array([d, o.roll_rad, g.theta[a], g.theta[b]]), o.tilt_rad)
    status = "clear" if best else ("tight" if possible_any else "refused")
    return PoseOutcome(status, None if best is None else best[1], (0.0, 0.0) if best is None else best[2],
                       search.resolution(h), digest.hexdigest(), run.orientations, run.states,
                       time.perf_counter() - t0, search.bounds(h))
