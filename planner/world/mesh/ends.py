"""The ends of an airway and the one that is the trachea's, from a coarse skeleton of the lumen.

The trachea is the widest, longest and straightest end of the tree: its terminal segment (from the
end to the first bifurcation, the carina) is about 18 mm across and 110 mm long, where a main
bronchus is 12 mm x 45 mm and a distal branch a few mm. Each end of the pruned skeleton is scored
by length x radius^2 x straightness (the volume of its terminal tube, discounted when it curls), so
the trachea wins whether its end is a flat cap, a rough cut, a rounded blind end or an open
boundary: nothing here looks at the shape of the end itself.

The grid is coarse (at least 0.8 mm, at most 2 M voxels): it only has to resolve the trachea and
the main bronchi. All geometry in mm, phantom frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.world.geometry.polyline import chord_turn_deg, path_length, unit
from planner.world.geometry.skeleton import anchored_skeleton, segments, skeleton_graph
from planner.world.geometry.topology import prune_spurs
from planner.world.geometry.voxels import voxelize_interior
from planner.world.geometry.wall import Wall

COARSE_VOXELS = 2_000_000
"""Voxel budget of the coarse skeleton that finds the ends."""


@dataclass(frozen=True)
class AirwayEnd:
    """One end of the airway skeleton and its terminal segment (end -> first junction)."""

    tip_mm: np.ndarray
    """(3,) the skeleton end (about one radius short of the real end), mm."""
    points_mm: np.ndarray
    """(M, 3) the terminal segment from the end to the first junction, mm."""
    length_mm: float
    """Length of the terminal segment, mm."""
    radius_mm: float
    """Median distance from the segment to the wall, mm."""
    straightness: float
    """Chord over length of the segment (1 = straight)."""

    @property
    def inward(self) -> np.ndarray:
        """(3,) unit: from the end into the airway, fitted over the segment's middle."""
        p = self.points_mm
        m = len(p)
        core = p[m // 6: max(m // 6 + 2, (5 * m) // 6)]
        if len(core) < 2:
            return unit(p[-1] - p[0])
        d = np.linalg.svd(core - core.mean(0))[2][0]
        return unit(d if d @ (p[-1] - p[0]) > 0 else -d)

    @property
    def score(self) -> float:
        """length x radius^2 x straightness^2: the trachea's is the largest."""
        return self.length_mm * self.radius_mm ** 2 * self.straightness ** 2


def airway_ends(mesh, caps: list[dict], wall: Wall | None = None) -> list[AirwayEnd]:
    """Every end of the pruned coarse skeleton of the closed lumen ``mesh``, highest score first
    (the trachea's first); ``caps`` are the mesh's flat caps (anchors, so stubby cut ends keep
    their skeleton end). Empty when the lumen has no skeleton with two ends."""
    wall = wall or Wall(mesh)
    ext = np.asarray(mesh.extents, float)
    h = max(0.8, float(np.cbrt(np.prod(ext + 8.0) / COARSE_VOXELS)))
    big = [c for c in caps if c["radius_mm"] >= 2.0 * h]
    inside, lo = voxelize_interior(mesh, h, margin_mm=max([c["radius_mm"] for c in big], default=0.0) + 3 * h)
    if inside.sum() < 27:
        return []
    S, node_vox = segments(skeleton_graph(anchored_skeleton(inside, lo, h, big)))
    node_pos = {k: lo + h * np.mean(np.asarray(v, float), axis=0) for k, v in node_vox.items()}
    # a cut end stays an end even when a lump of the wall near it makes its stub look like a spur
    prune_spurs(S, node_pos, wall.vertex_distance, None, 1.5, h, frozenset(), lo, protect=_cap_leaves(S, node_pos, big, h))
    ends = []
    sk = _Coarse(S, node_vox, node_pos, lo, h, wall.vertex_distance)
    for leaf in [n for n in S.nodes if S.degree(n) == 1]:
        vox = _terminal_path(S, node_vox, leaf, sk.through)
        if len(vox) < 3:
            continue
        pts = lo + h * np.asarray(vox, float)
        L = path_length(pts)
        r = float(np.median(wall.vertex_distance(pts)))
        chord = float(np.linalg.norm(pts[-1] - pts[0]))
        ends.append(AirwayEnd(tip_mm=pts[0], points_mm=pts, length_mm=L, radius_mm=r,
                              straightness=min(1.0, chord / max(L, 1e-9))))
    ends.sort(key=lambda e: -e.score)
    return _lone_tube_cut_first(ends, caps)


def _cap_leaves(S, node_pos: dict, caps: list[dict], h: float) -> frozenset:
    """The skeleton ends at a cap: for each cap, the end nearest its centre, within its radius
    plus two voxels."""
    leaves = [n for n in S.nodes if S.degree(n) == 1]
    out = set()
    for c in caps:
        near = [(float(np.linalg.norm(node_pos[n] - c["centre_mm"])), n) for n in leaves]
        near = [x for x in near if x[0] < c["radius_mm"] + 2 * h]
        if near:
            out.add(min(near, key=lambda x: x[0])[1])
    return frozenset(out)


def _lone_tube_cut_first(ends: list[AirwayEnd], caps: list[dict]) -> list[AirwayEnd]:
    """``ends``, the cut end first when they are the two ends of one unbranched tube (a lone
    trachea: both score the same, and the end that was cut (the larger flat cap at its tip; an
    organ model's mouth) is where a tube is entered; the other is rounded or a stub)."""
    if len(ends) != 2 or not np.allclose(ends[0].tip_mm, ends[1].points_mm[-1]):
        return ends

    def cut(e: AirwayEnd) -> float:
        near = [c["radius_mm"] for c in caps
                if np.linalg.norm(np.asarray(c["centre_mm"]) - e.tip_mm) <= 3.0 * e.radius_mm + 2.0]
        return max(near, default=0.0)

    return sorted(ends, key=lambda e: -cut(e))


def _terminal_path(S, node_vox: dict, leaf, through=None) -> list:
    """Voxel tuples from ``leaf`` through degree-2 key nodes to the first junction (or to the
    other end of an unbranched tube). ``through(junction, came_from, path so far)``: the key node
    the tube continues to when the junction is only a lump on its wall (else None: the path
    ends there)."""
    out: list = []
    prev, cur = None, leaf
    while True:
        edges = [(v, d) for _u, v, d in S.edges(cur, data=True) if v != prev]
        if len(edges) > 1:
            nxt = through(cur, prev, out) if through is not None else None
            edges = [(v, d) for v, d in edges if v == nxt][:1]
        if not edges:
            break
        nxt, data = edges[0]
        path = list(data["path"])
        if path[0] not in set(node_vox[cur]):
            path = path[::-1]  # stored from the other key node
        out.extend(path if not out else path[1:])
        prev, cur = cur, nxt
        if S.degree(cur) == 1 or cur == leaf:
            break
    return out


LUMP_RADII = 2.5
"""An arm of a junction that ends blind within this many lumen radii is a lump of the wall (a
blob near the cut, a recess of the larynx), not a branch..."""
LUMP_VOLUME = 0.1
"""...and so is a longer blind arm holding at most this fraction of the lumen volume beyond the
junction that the tube continues into (a pouch of the larynx beside the whole bronchial tree)."""
THROUGH_DEG = 40.0
"""A tube runs on through a junction of lumps when its one other arm turns less than this, deg."""


@dataclass(frozen=True)
class _Coarse:
    """The pruned coarse skeleton: the graph of key nodes, their voxels and positions, the grid,
    the wall distance (points (N, 3) mm -> (N,) mm)."""

    S: object
    node_vox: dict
    node_pos: dict
    lo: np.ndarray
    h: float
    dist: object

    def mm(self, path) -> np.ndarray:
        return self.lo + self.h * np.asarray(path, float)

    def through(self, junction, came, so_far: list):
        """The key node a tube arriving at ``junction`` from the key node ``came`` (voxel path
        ``so_far``) continues to: the junction's one arm that is not a lump (:data:`LUMP_RADII`,
        :data:`LUMP_VOLUME`), when it turns less than :data:`THROUGH_DEG` from the way the tube
        came; else None."""
        S = self.S
        r = float(self.dist(self.node_pos[junction][None])[0])
        arms = [(v, *_arm(S, self.node_vox, junction, v, d)) for _u, v, d in S.edges(junction, data=True) if v != came]
        blind = [a for a in arms if S.degree(a[1]) == 1]
        rest = [a for a in arms if S.degree(a[1]) != 1]
        if len(rest) > 1 or not arms or len(so_far) < 2:
            return None
        if not rest:  # every arm ends blind: the tube continues into the biggest, if the others are lumps
            rest = [max(blind, key=lambda a: self._volume(a[2]))]
            blind = [a for a in blind if a is not rest[0]]
            # and only short ones: beside a tube that itself ends blind, a long arm is a bronchus
            # (a two-bronchus tree), whatever its share of the volume
            if any(path_length(self.mm(a[2])) > LUMP_RADII * r for a in blind):
                return None
        v, end, path = rest[0]
        # a link shorter than the radius to another junction is the same wide junction: the turn is
        # judged there, on the way the tube came and the arm after the link
        link = S.degree(end) > 2 and path_length(self.mm(path)) < r
        if not link and chord_turn_deg(self.mm(so_far), self.mm(path), 2.0 * r) >= THROUGH_DEG:
            return None
        long = [a for a in blind if path_length(self.mm(a[2])) > LUMP_RADII * r]
        if long and max(self._volume(a[2]) for a in long) > LUMP_VOLUME * self._beyond(junction, v):
            return None
        return v

    def _volume(self, path) -> float:
        """Lumen volume along a voxel path (length x pi x median radius^2), mm^3."""
        p = self.mm(path)
        return path_length(p) * np.pi * float(np.median(self.dist(p))) ** 2 if len(p) > 1 else 0.0

    def _beyond(self, junction, first) -> float:
        """Lumen volume of the skeleton reached from ``junction`` through its neighbour ``first``
        without passing the junction again (every edge of it once), mm^3."""
        seen, stack = {first}, [first]
        while stack:
            for m in self.S.neighbors(stack.pop()):
                if m != junction and m not in seen:
                    seen.add(m)
                    stack.append(m)
        return sum(self._volume(d["path"]) for _u, _v, d in self.S.edges(seen, data=True))


def _arm(S, node_vox: dict, junction, first, data) -> tuple:
    """(the key node where the arm from ``junction`` over the edge to ``first`` (its ``data``)
    ends: a leaf or another junction, its voxel path from the junction)."""
    path = list(data["path"])
    if path[0] not in set(node_vox[junction]):
        path = path[::-1]
    prev, cur = junction, first
    while S.degree(cur) == 2:
        (v, d), = [(v, d) for _u, v, d in S.edges(cur, data=True) if v != prev][:1] or [(None, None)]
        if v is None or v == junction:
            break
        nxt = list(d["path"])
        if nxt[0] not in set(node_vox[cur]):
            nxt = nxt[::-1]
        path.extend(nxt[1:])
        prev, cur = cur, v
    return cur, path
