"""The world: phantom meshes, their airway tree, collision and the smooth SDF, certification.

Meshes in: ``mesh_io`` (formats) -> ``units`` -> ``repair`` -> ``caps`` (flat cut caps) ->
``entry`` (trachea cap and axis) -> ``phantom`` (``load_phantom``, the cached ``Phantom``);
``sidecar`` reads the ``NAME.json`` beside a mesh.

The airway tree: ``airway`` (``build_tree``, ``airway_tree``) runs ``voxels`` -> ``skeleton`` ->
``topology`` (spurs, loops) -> ``branches`` (ends, radii by ``sections``) -> ``junctions`` ->
``naming`` (names, ground-truth score) into the data types of ``tree``.

Generated phantoms: ``generator`` (settings, sidecar, files) from ``anatomy`` (the seeded tree)
and ``lumen_mesh`` (its surface).

Geometry: ``wall`` (the one ``Wall``: triangles, pseudo-normals, KD-trees, rays), ``closest``
(closest-point primitives), ``polyline``; ``collision`` (FCL ``CollisionModel``), ``sdf``
(B-spline SDF; ``sdf_spline`` evaluates it in numpy with its derivatives), ``certify`` (certified motions), ``targets`` (``--target`` resolution).
"""
