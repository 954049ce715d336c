"""Generated phantoms (imports geometry, mesh and airway, never clearance).

``generator`` (settings, sidecar, files) from ``anatomy`` (the seeded tree, named by the airway
room's tables) and ``lumen_mesh`` (its surface).
"""
