"""The skeleton of the lumen's voxels as a graph: thinning (scikit-image, Lee 1994) with every cut
end anchored, the 26-connected voxel graph (networkx), and its contraction to key nodes (ends and
merged junction clusters) joined by voxel paths.

Voxel (i, j, k) of a grid with corner ``lo_mm`` and pitch ``h`` has its centre at
``lo_mm + h * (i, j, k)``; graph nodes are voxel index tuples.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
from skimage.morphology import skeletonize

_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)])  # 13 half-neighbourhood offsets of 26-connectivity


def anchored_skeleton(inside: np.ndarray, lo_mm: np.ndarray, h: float, caps: list[dict]) -> np.ndarray:
    """One-voxel skeleton (nx, ny, nz) bool of the voxels ``inside``, with an end at every cap.

    Thinning erodes short, stubby branches (a segmental bronchus is about as long as it is wide)
    to nothing. Anchor every cut end: a one-voxel tail sticking out of each flat cap (``flat_caps``
    dicts) becomes a skeleton end that thinning must keep and connect through the stub; the tails
    (outside the lumen) are removed again afterwards.
    """
    mask = inside.copy()
    for c in caps:
        for t in np.arange(0.0, c["radius_mm"] + 2 * h, 0.5 * h):
            q = np.round((c["centre_mm"] + t * c["normal"] - lo_mm) / h).astype(int)
            if np.all(q >= 0) and np.all(q < mask.shape):
                mask[tuple(q)] = True
    return skeletonize(mask) & inside


def skeleton_graph(skel: np.ndarray):
    """networkx Graph of skeleton voxels (node = voxel index tuple), 26-connected, weighted by
    the step length in voxels."""
    vox = np.argwhere(skel)
    g = nx.Graph()
    g.add_nodes_from(map(tuple, vox))
    shape = np.array(skel.shape)
    for off in _OFFSETS:
        nb = vox + off
        ok = np.all((nb >= 0) & (nb < shape), axis=1)
        hit = np.zeros(len(vox), bool)
        hit[ok] = skel[nb[ok, 0], nb[ok, 1], nb[ok, 2]]
        w = float(np.linalg.norm(off))
        g.add_edges_from((tuple(p), tuple(q), {"w": w}) for p, q in zip(vox[hit], nb[hit]))
    return g


def _key_nodes(g):
    """Key node of every end and junction voxel of skeleton graph ``g``: adjacent junction voxels
    (degree >= 3) merge into one. Returns (key_of: voxel -> key id, node_vox: key id -> voxels)."""
    deg = dict(g.degree())
    junction = [n for n, d in deg.items() if d >= 3]
    jg = g.subgraph(junction)
    key_of = {}
    node_vox = {}
    kid = 0
    for comp in nx.connected_components(jg):
        for n in comp:
            key_of[n] = kid
        node_vox[kid] = list(comp)
        kid += 1
    for n, d in deg.items():
        if d == 1 or d == 0:
            key_of[n] = kid
            node_vox[kid] = [n]
            kid += 1
    return key_of, node_vox


def segments(g):
    """Contract a skeleton graph to key nodes (ends and merged junction clusters).
    Returns (S: MultiGraph of key ids with edge attr 'path' (list of voxel tuples from u to v),
    node_vox: key id -> list of voxels)."""
    key_of, node_vox = _key_nodes(g)
    S = nx.MultiGraph()
    S.add_nodes_from(node_vox)
    seen = set()
    for n0 in key_of:
        for nb in g.neighbors(n0):
            if nb in key_of and key_of[nb] == key_of[n0]:
                continue
            if (n0, nb) in seen:
                continue
            path = [n0, nb]
            prev, cur = n0, nb
            while cur not in key_of:
                nxt = [x for x in g.neighbors(cur) if x != prev]
                if not nxt:
                    break
                prev, cur = cur, nxt[0]
                path.append(cur)
            if cur not in key_of:
                continue
            seen.add((n0, nb))
            seen.add((cur, path[-2]))
            S.add_edge(key_of[n0], key_of[cur], path=path)
    # Pure deg-2 cycles with no key node (isolated rings) are dropped: they carry no branch.
    return S, node_vox


def edge_length(path, h: float) -> float:
    """Length of a voxel path (list of index tuples) on a grid of pitch ``h``, mm."""
    p = np.asarray(path, float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() * h)
