"""Clearance between the robot and a wall (imports geometry only).

``collision`` (FCL ``CollisionModel``), ``sdf`` (B-spline signed distance field; ``sdf_spline``
evaluates it in numpy with its derivatives), ``certify`` (certified motions).
"""
