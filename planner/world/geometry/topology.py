"""From the skeleton's segment graph to the tree's topology: spurs pruned, the root's component
kept, loops broken by a shortest-path tree from the root, and chains through degree-2 nodes merged.

A leaf whose tip sticks out less than ``spur_mm`` beyond the lumen radius at its junction is a
bump of the wall, not an airway. The graphs are the networkx MultiGraph of
:func:`planner.world.geometry.skeleton.segments` (key ids, edge attribute ``path``: voxel tuples).
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np

from planner.core.errors import MeshError
from planner.world.geometry.skeleton import edge_length


@dataclass(frozen=True)
class SkeletonGrid:
    """A skeleton multigraph with where its nodes are."""

    graph: object
    """The skeleton multigraph of segments (networkx; pruned in place by :func:`tree_edges`)."""
    node_vox: dict
    """Node key -> its voxels (K, 3) int."""
    node_pos: dict
    """Node key -> (3,) position, mm."""
    h: float
    """Voxel pitch, mm."""
    lo: np.ndarray | None = None
    """(3,) the grid's corner, mm (voxel v is at ``lo + h * v``), to measure whiskers by (None: no
    whisker test)."""


def tree_edges(grid: SkeletonGrid, dist_fn, root, spur_mm: float, warns: list, keep=frozenset()) -> dict:
    """Prune spurs, break loops from ``root``, merge chains.

    ``dist_fn``: points (N, 3) -> (N,) wall distance, mm; ``keep``: leaves never pruned (the cap
    anchors) unless they are whiskers. ``grid.graph`` is pruned in place and sentences are
    appended to ``warns``. Returns the directed edges {child key: (parent key, voxel path from
    parent to child)}.
    """
    S, node_vox, node_pos, h, lo = grid.graph, grid.node_vox, grid.node_pos, grid.h, grid.lo
    pruned = prune_spurs(S, node_pos, dist_fn, root, spur_mm, h, keep, lo)
    if S.number_of_edges() == 0:
        raise MeshError("the airway skeleton is empty: the lumen is thinner than two voxels; use a finer pitch")
    if root is None or root not in S:
        raise MeshError("internal: no root for the airway tree")
    comp = nx.node_connected_component(S, root)
    if len(comp) < S.number_of_nodes():
        warns.append(f"dropped {S.number_of_nodes() - len(comp)} skeleton pieces not connected to the trachea")
        S = S.subgraph(comp).copy()
    W, parent_of = _shortest_path_tree(S, len(comp), root, h, warns)
    edges = _merge_chains(W, parent_of, node_vox, root)
    if pruned > 50:
        warns.append(f"pruned {pruned} skeleton spurs (a rough surface)")
    return edges


def prune_spurs(S, node_pos, dist_fn, root, spur_mm: float, h: float, keep, lo=None,
                protect=frozenset()) -> int:
    """Remove spur leaves from ``S`` in place (iterated: removing a spur can turn a junction into
    a chain) and the nodes left without edges. ``lo``: grid corner, mm, for the whisker test (see
    :func:`tree_edges`); ``protect``: leaves never pruned, as the root. Returns how many spurs went."""

    def radius_at(key):
        return float(dist_fn(node_pos[key][None])[0])

    pruned = 0
    changed = True
    while changed:
        changed = False
        for u, v, kk, data in list(S.edges(keys=True, data=True)):
            du, dv = S.degree(u), S.degree(v)
            if (du == 1) == (dv == 1):
                continue  # not a leaf edge (or an isolated segment: kept, handled below)
            leaf, junc = (u, v) if du == 1 else (v, u)
            if leaf == root or leaf in protect:
                continue
            length = edge_length(data["path"], h)
            rj = radius_at(junc)
            protrude = length + radius_at(leaf) - rj
            # a short whisker a fifth as wide as the airway it leaves is a blob on a real
            # segmentation's wall (no bronchus leaves the trachea or a main bronchus that thin),
            # even where a terrace of the CT slices looked like a cap
            whisker = lo is not None and length < 2.5 * rj and \
                _width(data["path"], lo, h, dist_fn, node_pos[junc], rj) < 0.2 * rj
            if leaf in keep and not whisker:
                continue
            # a spur sticks out less than spur_mm beyond the lumen, or never leaves the junction's ball
            if protrude < spur_mm or length < rj or whisker:
                S.remove_edge(u, v, kk)
                S.remove_node(leaf)
                pruned += 1
                changed = True
        S.remove_nodes_from([n for n in list(S.nodes) if S.degree(n) == 0])
    return pruned


def _width(path, lo, h: float, dist_fn, junction_mm, rj: float) -> float:
    """Median wall distance along a voxel path outside the junction's ball (radius ``rj`` mm
    around ``junction_mm``), mm: the radius of the branch it runs along (inf if none is outside)."""
    p = np.asarray(lo, float) + h * np.asarray(path, float)
    out = p[np.linalg.norm(p - np.asarray(junction_mm, float), axis=1) > rj]
    return float(np.median(dist_fn(out))) if len(out) else np.inf


def _shortest_path_tree(S, n_nodes: int, root, h: float, warns: list):
    """Break loops: the simple graph W of the shortest edge between each pair of key nodes and the
    parent of every node on the shortest-path tree from ``root`` (``n_nodes`` nodes in ``S``).
    Returns (W, parent_of: key -> parent key)."""
    W = nx.Graph()
    for u, v, data in S.edges(data=True):
        length = edge_length(data["path"], h)
        if u == v:
            continue  # self-loop: a ring on a junction
        if not W.has_edge(u, v) or W[u][v]["w"] > length:
            W.add_edge(u, v, w=length, path=data["path"])
    loops = S.number_of_edges() - (n_nodes - 1)
    if loops > 0:
        warns.append(f"broke {loops} loop(s) in the skeleton (blobs or fused branches in the segmentation)")
    pred = nx.dijkstra_predecessor_and_distance(W, root, weight="w")[0]
    return W, {n: p[0] for n, p in pred.items() if p}


def _merge_chains(W, parent_of: dict, node_vox: dict, root) -> dict:
    """Join the paths through nodes with a single child (after pruning) into one edge each.
    Returns {child key: (parent key, voxel path parent -> child)}."""
    children = {}
    for c, p in parent_of.items():
        children.setdefault(p, []).append(c)

    def oriented(p, c):
        path = W[p][c]["path"]
        # path is stored u->v in voxel tuples; orient it from p's voxels to c's voxels
        pv = set(node_vox[p])
        return path if path[0] in pv else path[::-1]

    edges = {}

    def walk(p, c):
        path = list(oriented(p, c))
        while len(children.get(c, [])) == 1 and c != root:
            nxt = children[c][0]
            path += list(oriented(c, nxt))[1:]
            c = nxt
        edges[c] = (p, path)
        for cc in children.get(c, []):
            walk(c, cc)

    for c in children.get(root, []):
        walk(root, c)
    return edges
