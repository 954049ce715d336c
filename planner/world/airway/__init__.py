"""Skeleton to rooted, named airway tree (imports geometry only).

``airway`` (``build_tree``, ``airway_tree``) runs the geometry room's voxels -> skeleton ->
topology, then ``branches`` (ends, radii by ``sections``) -> ``junctions`` -> ``naming``
(``lobar_names`` from the tables of ``name_tables``, with confidences; ground-truth score) into
the data types of ``tree``. On the tree: ``patient_frame`` (declared, decided from the anatomy or
assumed) and ``locate`` (which branch holds a point).
"""
