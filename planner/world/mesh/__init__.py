"""Reading a wall mesh into a clean one in millimetres with its entry (imports geometry only).

``readers`` (the one registry of formats) -> ``mesh_io`` (``read_mesh``; ``vtk_io`` and
``label_map`` only when such a file is read) -> ``units`` -> ``repair`` -> ``organ_wall`` (walls
from HuBMAP organ meshes) -> ``ends`` (open airway ends) -> ``entry`` (trachea cap and axis);
``sidecar`` reads the ``NAME.json`` beside a mesh.
"""
