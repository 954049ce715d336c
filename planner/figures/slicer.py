"""A plan as files 3D Slicer opens over the patient's images: VTK polydata models (.vtp, VTK's own
XML writer) and markups (.mrk.json, Slicer's markups schema 1.0.3), all in the frame of the mesh
or label map the plan was made from.

Coordinates are written as the phantom has them (mm, the file's own frame) and each file says
which frame that is (``phantom.frame``, 'LPS' or 'RAS'): the models carry it as the string field
``SPACE`` that Slicer reads from .vtp files, the markups as ``coordinateSystem``. Written:

- ``robot_knot_K.vtp``: the body at knot K as tubes of the parts' real radii (rigid tube, both
  bending sections, needle), point data ``clearance_mm`` (exact FCL, per capsule);
- ``needle_path.vtp``: the needle tip over every knot (a polyline);
- ``centreline.vtp``: the tree's centrelines, one polyline per branch, cell data ``branch`` (index
  into ``branches.mrk.json``);
- ``branches.mrk.json``: one control point per branch at its middle, labelled with its name (and
  its confidence where the tree gives one);
- ``plan_points.mrk.json``: the entry, the target and the lesion (when the plan has one).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
from vtkmodules.vtkCommonCore import vtkPoints, vtkStringArray
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

from planner.core.atomic import atomic_write_json
from planner.core.errors import ConfigError
from planner.figures.view3d import motion, needle_tips, part_radius, tubes
from planner.model.body import body_model_for
from planner.model.kinematics import kinematics_for
from planner.world.clearance.collision import CollisionModel

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                  "Schema/markups-schema-v1.0.3.json#")


def polydata(points_mm: np.ndarray, cells: list, kind: str, frame: str) -> vtkPolyData:
    """vtkPolyData of ``points_mm`` (N, 3) with ``cells`` (lists of point indices) as triangles
    (``kind`` 'polys') or polylines ('lines'), tagged with Slicer's ``SPACE`` field ``frame`` (no
    cells: an empty model, e.g. the body at a knot where all of it is still behind the entry)."""
    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(points_mm, float), deep=True))
    sizes = np.array([len(c) for c in cells], np.int64)
    arr = vtkCellArray()
    arr.SetData(numpy_to_vtkIdTypeArray(np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64), deep=True),
                numpy_to_vtkIdTypeArray(np.concatenate([np.zeros(0, np.int64)] + [np.asarray(c, np.int64) for c in cells]),
                                        deep=True))
    poly = vtkPolyData()
    poly.SetPoints(pts)
    (poly.SetPolys if kind == "polys" else poly.SetLines)(arr)
    space = vtkStringArray()
    space.SetName("SPACE")
    space.InsertNextValue(frame)
    poly.GetFieldData().AddArray(space)
    return poly


def write_vtp(poly: vtkPolyData, path: Path) -> Path:
    w = vtkXMLPolyDataWriter()
    w.SetFileName(str(path))
    w.SetInputData(poly)
    if w.Write() != 1:
        raise ConfigError(f"could not write {path}")
    return path


def markups(points: list, frame: str) -> dict:
    """A Slicer markups document of one Fiducial list: ``points`` [(label, position (3,),
    description)] in ``frame`` ('LPS' or 'RAS')."""
    cps = [{"id": str(i + 1), "label": label, "description": desc, "associatedNodeID": "",
            "position": [float(x) for x in p], "orientation": [-1.0, 0, 0, 0, -1.0, 0, 0, 0, 1.0],
            "selected": True, "locked": True, "visibility": True, "positionStatus": "defined"}
           for i, (label, p, desc) in enumerate(points)]
    return {"@schema": MARKUPS_SCHEMA, "markups": [{"type": "Fiducial", "coordinateSystem": frame,
                                                    "coordinateUnits": "mm", "locked": True, "controlPoints": cps}]}


def chosen_knots(spec: str | None, n_insertion: int, n_all: int) -> list[int]:
    """Knot indices from ``--knots`` ('0,40,last'; default: first, middle and last of the
    insertion); ConfigError for one out of range."""
    if not spec:
        return sorted({0, n_insertion // 2, n_insertion - 1})
    out = []
    for word in spec.split(","):
        word = word.strip()
        k = n_all - 1 if word == "last" else int(word) if word.lstrip("-").isdigit() else None
        if k is None or not 0 <= k < n_all:
            raise ConfigError(f"--knots {spec!r}: {word!r} is not a knot 0-{n_all - 1} or 'last'")
        out.append(k)
    return sorted(set(out))


def _body_models(plan, phantom, robot, knots: list[int], out: Path, sides: int = 16) -> list[Path]:
    """``robot_knot_K.vtp`` for each knot K: the body's tubes with their clearance."""
    E = np.asarray(plan.phantom["entry2phantom"], float).reshape(4, 4)
    Q, tilt, _ = motion(plan)
    caps = body_model_for(kinematics_for(robot)).capsules(Q[knots], E, tilt_rad=tilt)
    clearance = CollisionModel.from_phantom(phantom).clearance(caps).clearance_mm
    radius = part_radius(robot, caps.parts)
    written = []
    for i, k in enumerate(knots):
        act = caps.active[i]
        v, tri = tubes(caps.p0_mm[i][act], caps.p1_mm[i][act], radius[act], sides)
        poly = polydata(v, list(tri), "polys", phantom.frame)
        c = numpy_to_vtk(np.repeat(clearance[i][act], 2 * sides).astype(float), deep=True)
        c.SetName("clearance_mm")
        poly.GetPointData().AddArray(c)
        written.append(write_vtp(poly, out / f"robot_knot_{k}.vtp"))
    return written


def write_slicer(plan, phantom, robot, out: Path, knots_spec: str | None = None) -> list[Path]:
    """Write the Slicer files of ``plan`` (made in ``phantom`` for ``robot``) into folder ``out``;
    the paths written."""
    if plan.phantom is None:
        raise ConfigError("a bench plan has no patient frame: --slicer needs a plan made in a phantom")
    out.mkdir(parents=True, exist_ok=True)
    frame = phantom.frame
    E = np.asarray(plan.phantom["entry2phantom"], float).reshape(4, 4)
    Q, tilt, _ = motion(plan)
    n_ins = sum(len(s) for s in plan.segments if s.kind == "insertion")
    written = _body_models(plan, phantom, robot, chosen_knots(knots_spec, n_ins, len(Q)), out)
    tips, _ = needle_tips(kinematics_for(robot), Q, E, tilt)
    written.append(write_vtp(polydata(tips, [np.arange(len(tips))], "lines", frame), out / "needle_path.vtp"))
    branches = phantom.tree.branches
    pts = [np.asarray(b.points_mm, float) for b in branches]
    starts = np.cumsum([0] + [len(p) for p in pts[:-1]])
    line = polydata(np.vstack(pts), [s + np.arange(len(p)) for s, p in zip(starts, pts)], "lines", frame)
    idx = numpy_to_vtk(np.arange(len(branches), dtype=np.int64), deep=True)
    idx.SetName("branch")
    line.GetCellData().AddArray(idx)
    written.append(write_vtp(line, out / "centreline.vtp"))
    names = [(b.name, p[len(p) // 2], _confidence(b)) for b, p in zip(branches, pts)]
    written.append(atomic_write_json(out / "branches.mrk.json", markups(names, frame), indent=1))
    target = plan.target or {}
    points = [("entry", E[:3, 3], "where the robot enters"),
              (f"target {target.get('name', '')}".strip(), target.get("point_mm", E[:3, 3]), "the plan's target")]
    lesion = getattr(plan, "lesion", None) or target.get("lesion")
    if isinstance(lesion, dict) and (lesion.get("centre_mm") or lesion.get("point_mm")):
        points.append(("lesion", lesion.get("centre_mm") or lesion.get("point_mm"), "the plan's lesion"))
    written.append(atomic_write_json(out / "plan_points.mrk.json", markups(points, frame), indent=1))
    return written


def _confidence(branch) -> str:
    c = getattr(branch, "confidence", None)
    return "" if c is None else f"confidence {c:.2f}" if isinstance(c, float) else f"confidence {c}"
