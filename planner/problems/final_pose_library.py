"""A library of final poses: every bend pair (or triple, for a 3-section robot) on a grid whose
needle tip can be put on the target by the push and the roll alone, ranked by how clear of the
wall the body is there.

In the entry frame the needle tip of configuration q = (depth, roll, theta1, theta2(, theta3)) is
``Rz(roll) tip_base(theta) + (0, 0, depth)``. So a target at distance rho from the entry axis is
reached exactly by any bends whose tip (in the base frame) is at distance rho from the base's
z axis, with a closed-form roll and depth: the level set of rho over a table of ``tip_base`` on a
grid of the bend limits, a curve of bend pairs for two sections, a surface of triples for three
(the goal sampler of RRT-Connect, planner.planning.seeds.rrt_connect, uses the same inverse
kinematics for two). For one target that is a few hundred candidate final poses; the
SDF at their body samples, for all of them in one numpy pass, ranks them by the final-pose
problem's own objective (needle direction, bends, clearance below the comfortable band) among
those clear by the margin.

Why: from a handful of fixed guesses (four rolls, straight or bent hard) with the body in the wall
the solver crawls (55-200 iterations of a 4-variable problem, 0.4 s for one target of
bronchus_s006), and where every guess ends against the wall a target is declared unreachable
although a clear pose exists (RRT-Connect's exact goal sampling finds such poses). From the best
candidate it converges in a few iterations, and a target is refused only when no candidate on the
whole grid is clear.

A tilted tube (``InsertionSettings.max_tilt_rad > 0``) is the same inverse kinematics in the
tilted tube's frame at the pivot (``planner.model.kinematics.tube2phantom``) instead of the entry
frame: :meth:`FinalPoseLibrary.candidates_tilted` stacks the candidates of a few tilts as (C, 6)
configurations (depth, roll, theta1, theta2, tilt_x, tilt_y), each tilt's depth capped where its
straight tube meets the wall, and :meth:`FinalPoseLibrary.rank` ranks them together.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from planner.core.casadi_buffer import Chunked
from planner.model.kinematics import tube2phantom
from planner.model.robot import Robot
from planner.problems.insertion import InsertionSettings, InsertionTarget, Scene
from planner.problems.taylor_nlp import LocalSDF

GRID_POINTS = {2: 61, 3: 25}
"""Grid points per bend axis by the robot's section count: 1° steps of ±30° for two sections; for
three, 2.5° (25^3 bends: the level set is a surface, 600 to 1800 candidates on the main and lobar
bronchi of the default phantom, each ranked by its body's SDF; 1° would give tens of thousands)."""


class FinalPoseLibrary:
    """Tip positions of a (grid,) * n table of bends over the bend limits, for one robot of n sections.

    ``kin_tip`` is the CasADi Function theta (n,) -> (tip_mm (3,), tip_dir (3,)) in the base frame;
    ``body_fn`` (q (2 + n,), entry2phantom (4, 4)) -> (points_mm (3, N), axial_mm (1, N)) in the
    phantom; ``r_body (N,)`` mm; ``clearance(sdf (1, N), axial (1, N))`` the final-pose problem's
    clearance of the body samples (numbers); ``grid`` the points per axis (default
    :data:`GRID_POINTS` of the section count).
    """

    def __init__(self, robot: Robot, kin_tip: ca.Function, body_fn: ca.Function, clearance, grid: int | None = None):
        self.n = robot.n_sections
        grid = grid or GRID_POINTS[self.n]
        self.axes = [np.linspace(-lim, lim, grid) for lim in robot.bend_limits_rad]
        """The grid's bends (grid,) rad, one array a section."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        self._tip = Chunked(kin_tip, 128)  # numbers, any count, no map per count
        self._body = Chunked(body_fn, 128)
        tip, _ = self._tip(np.vstack([T.ravel() for T in mesh]))  # (3, G^n) tip points
        self.rho = np.hypot(tip[0], tip[1]).reshape((grid,) * self.n)
        self.clearance = clearance

    def bend_pairs(self, rho: float) -> np.ndarray:
        """(P, n) bends (theta1, theta2(, theta3)) whose tip is about ``rho`` mm from the base's z axis
        (linear interpolation along the grid's edges, in every direction, the last axis first)."""
        f = self.rho - rho
        out = []
        for axis in reversed(range(self.n)):
            lo = tuple(slice(None, -1) if d == axis else slice(None) for d in range(self.n))
            hi = tuple(slice(1, None) if d == axis else slice(None) for d in range(self.n))
            a, b = f[lo], f[hi]
            idx = np.nonzero((a <= 0) != (b <= 0))
            w = a[idx] / (a[idx] - b[idx])
            cols = [self.axes[d][idx[d]] for d in range(self.n)]
            t, i = self.axes[axis], idx[axis]
            cols[axis] = t[i] + w * (t[i + 1] - t[i])
            out.append(np.column_stack(cols))
        return np.vstack(out)

    def candidates(self, scene: Scene, point_mm: np.ndarray, d_lo: float, d_hi: float, tilt_rad=None) -> np.ndarray:
        """(C, 2 + n) configurations whose needle tip is on ``point_mm`` (3,) (phantom frame) with the
        base depth within [d_lo, d_hi] mm (the tube tilted by ``tilt_rad`` (2,), if given)."""
        frame = scene.entry2phantom if tilt_rad is None else tube2phantom(scene.entry2phantom, *map(float, tilt_rad))
        local = np.linalg.solve(frame, np.append(point_mm, 1.0))[:3]
        pairs = self.bend_pairs(math.hypot(local[0], local[1]))
        if not len(pairs):
            return np.zeros((0, 2 + self.n))
        tip = self._tip(pairs.T)[0]  # (3, P) base frame
        roll = np.arctan2(local[1], local[0]) - np.arctan2(tip[1], tip[0])
        roll = (roll + math.pi) % (2 * math.pi) - math.pi
        depth = local[2] - tip[2]
        # (roll + pi, -theta1, -theta2(, -theta3)) is the same body (every bending plane flips): of the two,
        # keep the one that rolls the tube less, |roll| <= 90 deg.
        flip = np.abs(roll) > math.pi / 2
        roll = np.where(flip, roll - math.pi * np.sign(roll), roll)
        pairs = np.where(flip[:, None], -pairs, pairs)
        Q = np.column_stack([depth, roll, pairs])
        return Q[(depth >= d_lo) & (depth <= d_hi)]

    def candidates_tilted(self, scene: Scene, point_mm: np.ndarray, d_lo: float, d_hi, tilts: np.ndarray) -> np.ndarray:
        """(C, 4 + n) configurations (depth, roll, the n bends, tilt_x, tilt_y) with the needle tip on
        ``point_mm`` for each of ``tilts`` (T, 2), the depth within [d_lo, d_hi[t]] (``d_hi`` (T,)
        per tilt: where its straight tube meets the wall)."""
        out = [np.zeros((0, 4 + self.n))]
        for t, hi in zip(np.atleast_2d(tilts), np.broadcast_to(d_hi, (len(np.atleast_2d(tilts)),)), strict=True):
            Q = self.candidates(scene, point_mm, d_lo, float(hi), t)
            out.append(np.column_stack([Q, np.tile(t, (len(Q), 1))]))
        return np.vstack(out)

    def rank(self, scene: Scene, target: InsertionTarget, Q: np.ndarray, sdf: LocalSDF, margin: float,
             st: InsertionSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Candidates ``Q`` (C, 2 + n), or (C, 4 + n) with the tube's tilt, sorted best first: (Q, smallest
        clearance (C,) mm, score (C,)).

        Score: the final-pose objective at an exact tip (needle direction, a little bend, a little
        tilt, squared clearance below ``comfort_mm``), plus 1e3 for a candidate closer than
        ``margin`` to the wall (those come last, the clearest first)."""
        C = len(Q)
        if not C:
            return Q, np.zeros(0), np.zeros(0)
        nq = 2 + self.n
        tilted = Q.shape[1] == nq + 2
        if tilted:
            frames = _frames(scene.entry2phantom, Q[:, nq:nq + 2])  # (C, 4, 4) the tilted tubes at the pivot
            pts, _ = self._body(Q[:, :nq].T, frames.transpose(1, 0, 2).reshape(4, 4 * C))
            n = pts.shape[1] // C
            # Ahead of the entry plane is the anatomy's, not the tilted frame's: measure along the entry axis.
            axial = (scene.entry_axis @ (pts - scene.entry_origin[:, None])).reshape(C, n)
            R = frames[:, :3, :3]
        else:
            pts, axial = self._body(Q.T, scene.entry2phantom)
            n = pts.shape[1] // C
            R = scene.entry2phantom[:3, :3]
        v, _, _ = sdf.evaluate(pts.T)
        cl = self.clearance(v.reshape(C, n), np.asarray(axial).reshape(C, n))  # (C, N)
        least = cl.min(axis=1)
        _, tip_dir = self._tip(Q[:, 2:nq].T)
        # Needle direction in the phantom frame: the base-frame direction rolled about the tube's axis.
        d = tip_dir
        c, s = np.cos(Q[:, 1]), np.sin(Q[:, 1])
        d_entry = np.vstack([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])
        cos = target.direction @ (R @ d_entry) if not tilted else np.einsum("j,cjk,kc->c", target.direction, R, d_entry)
        score = (st.w_direction * (1 - cos) + 0.01 * np.sum(Q[:, 2:nq] ** 2, axis=1)
                 + 0.1 * np.sum(np.maximum(0.0, st.comfort_mm - cl) ** 2, axis=1))
        if tilted:
            score = score + st.w_tilt * np.sum(Q[:, nq:nq + 2] ** 2, axis=1)
        score = np.where(least >= margin, score, 1e3 - least)
        order = np.argsort(score, kind="stable")
        return Q[order], least[order], score[order]


def _frames(entry2phantom: np.ndarray, tilts: np.ndarray) -> np.ndarray:
    """(C, 4, 4) the tilted tube's frame for each row of ``tilts`` (C, 2) (one evaluation per
    distinct tilt: the candidates share a few)."""
    uniq, inv = np.unique(tilts, axis=0, return_inverse=True)
    F = np.stack([tube2phantom(entry2phantom, float(tx), float(ty)) for tx, ty in uniq])
    return F[np.asarray(inv).ravel()]


def distinct(Q: np.ndarray, count: int, roll_rad: float = math.radians(20.0), bend_rad: float = math.radians(6.0)):
    """The first ``count`` rows of ``Q`` (C, 2 + n[+ 2]) that differ from every row kept before by more than
    ``roll_rad`` of roll or ``bend_rad`` of either bend or tilt (different basins, not neighbours)."""
    kept: list[np.ndarray] = []
    for q in Q:
        if any(abs((q[1] - k[1] + math.pi) % (2 * math.pi) - math.pi) <= roll_rad
               and np.all(np.abs(q[2:] - k[2:]) <= bend_rad) for k in kept):
            continue
        kept.append(q)
        if len(kept) == count:
            break
    return kept
