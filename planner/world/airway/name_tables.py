"""The branch-name table shared by real-mesh naming (``lobar_names``) and the phantom generator.

``CHILD_NAMES``: parent -> (upper/first child, lower/second child) for the first generations
below the main bronchi. The generator makes the "upper" child the one whose direction points more
superiorly (+z); real-tree naming gives the first name to the side branch (RUL, RML, LUL, B6 of the
LLL, the upper division) and the second to the continuation, by subtree size and direction.
"""

CHILD_NAMES = {
    "RMB": ("RUL", "BI"),
    "LMB": ("LUL", "LLL"),
    "RUL": ("RUL_apical", "RUL_anterior"),
    "BI": ("RML", "RLL"),
    "LUL": ("LUL_upper", "Lingula"),
    "LLL": ("LLL_superior", "LLL_basal"),
}
"""Anatomical names of the first generations: parent -> (upper child, lower child)."""
