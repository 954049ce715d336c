"""The robot body as capsules in the phantom frame (numbers for FCL, symbols for the optimiser).

A configuration is ``q = (depth_mm, roll_rad, theta1_rad, theta2_rad)`` (a 3-section robot adds
``theta3_rad``: ``q`` has 2 + n entries, n the robot's sections); the base frame sits in the
phantom at ``base2phantom = entry2phantom @ base2entry(depth_mm, roll_rad)`` (planner.model.kinematics).
A tilted tube (``tilt_rad = (tilt_x_rad, tilt_y_rad)``, one for a whole motion) pivots about the
entry origin: ``base2entry(depth_mm, roll_rad, tilt_x_rad, tilt_y_rad)``.

The body is cut into *pieces* along the centreline arclength: the straight base piece, every joint
pitch of each bending arc, the straight connector, and the needle. Each piece becomes one capsule
whose axis is the chord between the piece's end points; for a bent arc piece the radius is inflated
by the chord's sagitta, so the capsule always contains the true tube around the arc (exactly, not
"approximately": every arc point lies within the sagitta of its chord). Capsule hemispheres make
the free ends (the distal end of the body, the needle tip) at most one radius longer than the real
flat ends: conservative, never optimistic. Each capsule names the segment S0..S12 (or ``needle``,
``rigid_tube``) that contains its midpoint.

The rigid tube (OD ``robot.rigid_tube_diameter_mm``) runs from the base back along the base's -z
axis; only its part in front of the entry plane (``z_entry >= 0``) is inside the anatomy. Every
capsule is clipped to that half-space; capsules wholly behind it are inactive and never collide.
The half-space is the anatomy's, so it does not tilt with the tube: a tilted tube still runs back
to the entry plane, which it crosses at the pivot (its axis passes through the entry origin).

Positions come from the one CasADi FK (``planner.model.kinematics.frame_at_arclength``) through
``casadi.Function`` objects, evaluated in batches with ``Function.map``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from planner.core.casadi_buffer import Chunked
from planner.core.errors import ConfigError
from planner.model.kinematics import Kinematics, base2entry, frame_at_arclength, tube2phantom
from planner.model.robot import Robot

RIGID_TUBE = "rigid_tube"
NEEDLE = "needle"


@dataclass(frozen=True)
class Capsules:
    """Capsules of the robot body for one or many configurations, phantom frame, mm.

    Leading shape ``B`` is ``()`` for one configuration or ``(K,)`` for a batch.
    """

    p0_mm: np.ndarray
    """(*B, M, 3) first end point of each capsule axis."""
    p1_mm: np.ndarray
    """(*B, M, 3) second end point of each capsule axis."""
    radius_mm: np.ndarray
    """(*B, M) capsule radius (body radius plus the arc sagitta for bent pieces)."""
    active: np.ndarray
    """(*B, M) bool: False for capsules wholly behind the entry plane (outside the anatomy)."""
    parts: tuple[str, ...]
    """(M,) body part of each capsule: 'S0'..'S12', 'needle' or 'rigid_tube'."""

    def __len__(self) -> int:
        return len(self.parts)

    def config(self, k: int) -> Capsules:
        """The capsules of configuration ``k`` of a batch."""
        return Capsules(self.p0_mm[k], self.p1_mm[k], self.radius_mm[k], self.active[k], self.parts)


@dataclass(frozen=True)
class _Piece:
    s0_mm: float
    s1_mm: float
    part: str
    radius_mm: float
    section: int | None
    """0, 1, 2 for a piece of bending section 1, 2, 3 (its chord gets a sagitta), None for straight."""
    arc_length_mm: float


def _pieces(robot: Robot) -> list[_Piece]:
    """Centreline pieces base -> needle tip, one capsule each (see module docstring)."""
    seg_s = robot.segment_arclengths_mm()
    raw: list[tuple[float, float, int | None, float]] = []
    a = 0.0
    layout = [(robot.base_length_mm, None, 1)]
    for k, sec in enumerate(robot.sections):
        if k > 0:
            layout.append((robot.connector_length_mm, None, 1))
        layout.append((sec.arc_length_mm, k, sec.joints))
    for length, section, n in layout:
        if length <= 0:
            continue
        edges = np.linspace(a, a + length, n + 1)
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            raw.append((float(lo), float(hi), section, length))
        a += length
    pieces = []
    for lo, hi, section, length in raw:
        mid = 0.5 * (lo + hi)
        idx = int(np.searchsorted(seg_s, mid, side="right") - 1)
        pieces.append(_Piece(lo, hi, f"S{idx}", robot.radius_mm, section, length))
    if robot.needle_length_mm > 0:
        pieces.append(_Piece(a, a + robot.needle_length_mm, NEEDLE, robot.needle_diameter_mm / 2, section=None,
                             arc_length_mm=robot.needle_length_mm))
    return pieces


def body_radius_mm(robot: Robot, s_mm) -> np.ndarray:
    """(N,) radius (mm) of the body at centreline arclengths ``s_mm (N,)``: the tube's up to the
    end of the body, the needle's beyond."""
    s = np.asarray(s_mm, float)
    return np.where(s <= robot.body_length_mm + 1e-9, robot.radius_mm, robot.needle_diameter_mm / 2)


def centreline_in_phantom_fn(robot: Robot, arclengths_mm) -> ca.Function:
    """CasADi Function (q (2 + n,) = [depth_mm, roll_rad, theta1_rad, theta2_rad(, theta3_rad)],
    entry2phantom (4, 4)) -> (points_mm (3, N) the centreline at ``arclengths_mm (N,)`` in the
    phantom frame, axial_mm (1, N) their coordinate along the entry axis, > 0 ahead of the entry
    plane)."""
    n = robot.n_sections
    q = ca.SX.sym("q", 2 + n)
    E = ca.SX.sym("entry2phantom", 4, 4)
    bends = [q[2 + k] for k in range(n)]
    base = ca.horzcat(*[frame_at_arclength(robot, float(s), *bends)[:, 3] for s in arclengths_mm])  # (4, N)
    entry = base2entry(q[0], q[1]) @ base  # homogeneous points in the entry frame
    return ca.Function("centreline_in_phantom", [q, E], [(E @ entry)[:3, :], entry[2, :]], ["q", "entry2phantom"],
                       ["points_mm", "axial_mm"])


def _check_entry2phantom(entry2phantom) -> np.ndarray:
    T = np.asarray(entry2phantom, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(f"entry2phantom must be a finite (4, 4) pose, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6:
        raise ConfigError("entry2phantom rotation is not orthonormal; build it with planner.model.kinematics.entry_frame")
    return T


def check_configurations(q, n_sections: int = 2) -> np.ndarray:
    """``q`` (2 + n,) or (K, 2 + n) as a float (K, 2 + n) array (n = ``n_sections``); raise
    ConfigError naming what is wrong."""
    Q = np.asarray(q, float)
    if Q.ndim == 1:
        Q = Q[None, :]
    if Q.ndim != 2 or Q.shape[1] != 2 + n_sections:
        bends = ", ".join(f"theta{k + 1}_rad" for k in range(n_sections))
        raise ConfigError(f"configurations must be (K, {2 + n_sections}) = (depth_mm, roll_rad, {bends}), got shape {Q.shape}")
    if not np.all(np.isfinite(Q)):
        raise ConfigError("configurations contain NaN or infinity")
    return Q


class BodyModel:
    """Capsule and point models of one robot's body. Build with :func:`body_model_for` (cached).

    ``q`` has 2 + n entries (depth, roll, one bend a section); 4 for the paper's two sections.

    - :meth:`capsules` ``(q (4,) or (K, 4), entry2phantom (4, 4), tilt_rad=(0, 0)) -> Capsules``
    - :attr:`points_fn` CasADi ``(q (4,), entry2phantom (4, 4)) -> points_mm (3, P)``: the dense
      centreline samples ``kin.body_s_mm`` in the phantom frame (for the optimiser's SDF
      constraints); :attr:`point_radius_mm` (P,) the body radius at each sample.
    - :meth:`body_points` (one q) / :meth:`points_batch` (K, 4): those samples as numbers.
    - :meth:`tube_points` CasADi expression of points along the rigid tube inside the phantom.
    """

    def __init__(self, kin: Kinematics):
        self.kin = kin
        robot = kin.robot
        self.robot = robot
        self._pieces = _pieces(robot)
        s_knots = [p.s0_mm for p in self._pieces] + [self._pieces[-1].s1_mm]
        self.knot_s_mm = np.array(s_knots)
        n = robot.n_sections
        self.n_q = 2 + n  # entries of a configuration: depth, roll and one bend a section
        th = ca.SX.sym("theta", n)
        pts = ca.horzcat(*[frame_at_arclength(robot, s, *[th[k] for k in range(n)])[:3, 3] for s in s_knots])
        q = ca.SX.sym("q", 2 + n)
        E = ca.SX.sym("entry2phantom", 4, 4)
        B2E = base2entry(q[0], q[1])
        # Knot points and the base z axis, in the entry frame and in the phantom frame.
        base_knots = ca.Function("knots_base", [th], [pts])(q[2:2 + n])
        hom = ca.vertcat(base_knots, ca.DM.ones(1, len(s_knots)))
        knots_entry = (B2E @ hom)[:3, :]
        self._knots_fn = ca.Function("knots_entry", [q], [knots_entry, B2E[:3, 2], B2E[:3, 3]])
        # The same with the tube tilted (tilt (2,) rad): a second Function, so that an untilted
        # motion is evaluated by the untilted expressions exactly (no zero tilt folded in).
        tilt = ca.SX.sym("tilt", 2)
        B2E_t = base2entry(q[0], q[1], tilt[0], tilt[1])
        self._knots_tilt_fn = ca.Function("knots_entry_tilted", [q, tilt], [(B2E_t @ hom)[:3, :], B2E_t[:3, 2],
                                                                              B2E_t[:3, 3]])
        self.parts = tuple(p.part for p in self._pieces) + (RIGID_TUBE,)
        self._piece_len = np.array([p.s1_mm - p.s0_mm for p in self._pieces])
        self._piece_r = np.array([p.radius_mm for p in self._pieces])
        self._piece_sec = np.array([-1 if p.section is None else p.section for p in self._pieces])
        self._piece_arc = np.array([p.arc_length_mm for p in self._pieces])
        self.tube_radius_mm = robot.rigid_tube_diameter_mm / 2
        # Dense points for the optimiser.
        points_mm, _ = centreline_in_phantom_fn(robot, kin.body_s_mm)(q, E)
        self.points_fn = ca.Function("body_points_phantom", [q, E], [points_mm], ["q", "entry2phantom"], ["points_mm"])
        self._maps: dict[str, Chunked] = {}
        self.point_radius_mm = body_radius_mm(robot, kin.body_s_mm)

    # ---- numeric -----------------------------------------------------------------------
    def capsules(self, q, entry2phantom, tilt_rad=(0.0, 0.0)) -> Capsules:
        """Capsules (phantom frame) of configuration(s) ``q`` (4,) or (K, 4), the tube tilted by
        ``tilt_rad`` (tilt_x_rad, tilt_y_rad) about the entry origin (the same for every q).

        Returns a single-configuration :class:`Capsules` for ``q`` of shape (4,), a batch otherwise.
        """
        single = np.asarray(q).ndim == 1
        Q = check_configurations(q, self.n_q - 2)
        E = _check_entry2phantom(entry2phantom)
        tilt = check_tilt(tilt_rad)
        K = len(Q)
        if tilt is None:
            knots, zax, org = self._numeric(self._knots_fn)(Q.T)
        else:
            knots, zax, org = self._numeric(self._knots_tilt_fn)(Q.T, tilt)
        knots = knots.reshape(3, K, -1).transpose(1, 2, 0) if K > 1 else knots.T[None]  # (K, P+1, 3)
        zax = zax.reshape(3, K).T
        org = org.reshape(3, K).T
        a, b = knots[:, :-1], knots[:, 1:]
        # Sagitta of each bent chord: an arc piece of angle phi and length L deviates from its
        # chord by at most (L / phi) (1 - cos(phi / 2)).
        theta = np.where(self._piece_sec[None] >= 0, Q[:, 2 + np.maximum(self._piece_sec, 0)], 0.0)
        phi = np.abs(theta) * self._piece_len / self._piece_arc
        small = phi < 1e-6
        sag = np.where(small, self._piece_len * phi / 8, self._piece_len * (1 - np.cos(phi / 2)) / np.where(small, 1, phi))
        r = self._piece_r[None] + sag
        # Rigid tube: from the base back along -z_base to the entry plane (z_entry = 0), at most
        # its physical length (tilted, it meets the plane at the pivot: t_plane = depth).
        with np.errstate(divide="ignore", invalid="ignore"):
            t_plane = np.where(zax[:, 2] > 1e-12, org[:, 2] / zax[:, 2], np.inf)
        t_tube = np.clip(np.minimum(t_plane, self.robot.rigid_tube_length_mm), 0.0, None)
        ta = org
        tb = org - zax * t_tube[:, None]
        a = np.concatenate([a, ta[:, None]], axis=1)
        b = np.concatenate([b, tb[:, None]], axis=1)
        r = np.concatenate([r, np.full((K, 1), self.tube_radius_mm)], axis=1)
        a, b, active = _clip_to_entry_half_space(a, b)
        active[:, -1] &= t_tube > 0
        # Entry frame -> phantom frame.
        Rm, t = E[:3, :3], E[:3, 3]
        p0 = a @ Rm.T + t
        p1 = b @ Rm.T + t
        caps = Capsules(p0, p1, r, active, self.parts)
        return caps.config(0) if single else caps

    def tube_points(self, q, entry2phantom, spacing_mm: float = 2.0, max_length_mm: float | None = None):
        """CasADi (3, T) points on the rigid tube's axis in the phantom frame, ``spacing_mm`` apart
        from the base backwards; points that would lie behind the entry plane are clamped onto it
        (the entry origin's axis), so they stay inside the anatomy and never constrain. Assumes no
        tilt (the tube lies on the entry axis). ``q`` may be symbolic (4,)."""
        if spacing_mm <= 0:
            raise ConfigError(f"spacing_mm must be > 0, got {spacing_mm}")
        L = self.robot.rigid_tube_length_mm if max_length_mm is None else float(max_length_mm)
        offsets = np.arange(0.0, L + 1e-9, spacing_mm)
        E = ca.DM(_check_entry2phantom(entry2phantom)) if not isinstance(entry2phantom, (ca.MX, ca.SX)) else entry2phantom
        cols = []
        for o in offsets:
            z = ca.fmax(q[0] - o, 0.0)
            cols.append(E[:3, 3] + E[:3, 2] * z)
        return ca.horzcat(*cols)

    def body_points(self, q, entry2phantom, tilt_rad=(0.0, 0.0)) -> np.ndarray:
        """Dense centreline samples (P, 3) mm in the phantom frame for one configuration ``q`` (4,),
        the tube tilted by ``tilt_rad``."""
        Q = check_configurations(q, self.n_q - 2)
        E = _tube_frame(_check_entry2phantom(entry2phantom), check_tilt(tilt_rad))
        return self._numeric(self.points_fn)(Q[0], E)[0].T

    def points_batch(self, Q: np.ndarray, entry2phantom, tilt_rad=(0.0, 0.0)) -> np.ndarray:
        """Dense centreline samples (K, P, 3) mm in the phantom frame for configurations (K, 4), the
        tube tilted by ``tilt_rad`` (tilt_x_rad, tilt_y_rad)."""
        Q = check_configurations(Q, self.n_q - 2)
        E = _tube_frame(_check_entry2phantom(entry2phantom), check_tilt(tilt_rad))
        out = self._numeric(self.points_fn)(Q.T, E)[0]
        return out.reshape(3, len(Q), -1).transpose(1, 2, 0)

    def _numeric(self, f: ca.Function) -> Chunked:
        """``f`` mapped over any number of configurations on numpy arrays, in chunks of 64 (one map
        per Function, built on first use: a map per count cost 10-17 ms to build and first call,
        and certification asks for new counts on every plan; no DM conversions either, 7 of
        7.2 ms for 781 configurations)."""
        if f.name() not in self._maps:
            self._maps[f.name()] = Chunked(f, 64)
        return self._maps[f.name()]


def check_tilt(tilt_rad) -> np.ndarray | None:
    """``tilt_rad`` (tilt_x_rad, tilt_y_rad) as a finite (2,) array, None for no tilt (0, 0 or
    None); ConfigError naming what is wrong."""
    if tilt_rad is None:
        return None
    t = np.asarray(tilt_rad, float).ravel()
    if t.shape != (2,) or not np.all(np.isfinite(t)):
        raise ConfigError(f"tilt_rad must be two finite angles (tilt_x_rad, tilt_y_rad), got {tilt_rad!r}")
    if abs(t[0]) >= np.pi / 2 or abs(t[1]) >= np.pi / 2:
        raise ConfigError(f"tilt_rad {t.tolist()} turns the tube out of the entry half-space; a tilt is a few degrees")
    return None if not t.any() else t


def _tube_frame(E: np.ndarray, tilt: np.ndarray | None) -> np.ndarray:
    """The entry frame ``E`` (4, 4) tilted by ``tilt`` about its origin (``E`` itself for None)."""
    return E if tilt is None else tube2phantom(E, float(tilt[0]), float(tilt[1]))


def _clip_to_entry_half_space(a: np.ndarray, b: np.ndarray):
    """Clip segments a->b (K, M, 3), entry frame, to z >= 0. Returns (a', b', active (K, M))."""
    za, zb = a[..., 2], b[..., 2]
    active = (za >= 0) | (zb >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(za != zb, za / (za - zb), 0.0)
    cut = a + (b - a) * t[..., None]
    a2 = np.where((za < 0)[..., None], cut, a)
    b2 = np.where((zb < 0)[..., None], cut, b)
    return a2, b2, active


@lru_cache(maxsize=8)
def body_model_for(kin: Kinematics) -> BodyModel:
    """The (cached) BodyModel of a Kinematics."""
    return BodyModel(kin)
