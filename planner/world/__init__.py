"""The world: phantom meshes, their airway tree, the robot's clearance from the wall.

Rooms (each imports only the rooms named; tests/test_architecture.py holds it):

- ``geometry``: shared by the rooms below: ``polyline``, ``closest`` (closest-point primitives),
  ``wall`` (the one ``Wall``: triangles, pseudo-normals, KD-trees, rays), ``caps`` (flat cut
  caps), ``voxels``, ``skeleton``, ``topology``. Imports no other room.
- ``mesh``: a file to a clean lumen with its entry: ``readers`` (the one registry of formats),
  ``load`` (the stages: source -> read -> to_millimetres -> repair -> find_caps -> find_entry),
  ``units``, ``repair``, ``organ_wall``, ``ends``, ``entry``, ``sidecar``. Imports geometry.
- ``airway``: skeleton to rooted, named tree: ``airway`` (``build_tree``, ``airway_tree``),
  ``branches``, ``sections``, ``junctions``, ``naming``, ``lobar_names``, ``name_tables``
  (``CHILD_NAMES``), ``tree`` (the data types), ``version`` (the tree cache key from the source),
  ``patient_frame`` (the frame and how it was decided), ``locate`` (which branch holds a point).
  Imports geometry.
- ``clearance``: ``collision`` (FCL ``CollisionModel``), ``sdf`` (B-spline SDF; ``sdf_spline``
  evaluates it in numpy with its derivatives), ``certify`` (certified motions). Imports geometry.
- ``generator``: procedural phantoms: ``generator`` from ``anatomy`` (the seeded tree) and
  ``lumen_mesh`` (its surface). Imports geometry, mesh (the sidecar's name) and airway (the names).

At the top, composing the rooms: ``phantom`` (``load_phantom``: the mesh stages, cached, then
lazily the tree and the clearance wall of a ``Phantom``) and ``targets`` (``--target`` resolution).
"""
