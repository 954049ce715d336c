"""Shared geometry of a wall mesh, used by the mesh, airway and clearance rooms (imports no other room).

``polyline`` (arc length, resampling, smoothing), ``closest`` (closest-point primitives),
``wall`` (the one ``Wall``: triangles, pseudo-normals, KD-trees, rays), ``caps`` (flat cut caps of
a mesh), ``voxels`` (the lumen as a voxel grid), ``skeleton`` (its medial graph) and ``topology``
(spurs, loops, the tree's edges).
"""
