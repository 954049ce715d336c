"""The plan in 3D: one self-contained HTML file (plotly, its plotly.js embedded; nothing fetched).

    scene(plan, phantom, robot)   -> Scene: the geometry, phantom frame, mm (numbers only)
    viewer_figure(scene)          -> plotly Figure: airway, tree, entry/target/lesion, the robot per
                                     knot as plotly frames with a slider and a play button
    write_viewer(scene, path)     -> the HTML file (works offline; ``#knot=N`` / ``#knot=last``
                                     opens it at a knot)

The robot at a knot is drawn from the capsules the certificate checked
(:meth:`planner.model.body.BodyModel.capsules`): each capsule's axis as a tube of the part's real
radius (body, needle, rigid tube; the capsule's own radius is inflated by the sagitta of a bent
chord), coloured by that capsule's exact FCL clearance to the wall
(:class:`planner.world.clearance.collision.CollisionModel`). The sweep's knots hold the insertion's
final depth, roll and tilt. The jet's landing track is the sweep's ``footprint_mm`` on the wall
patch's tangent plane (within ``raycast_gap_max_mm`` of the wall hits the planner cast).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import plotly.graph_objects as go
import trimesh
from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

from planner.core.errors import ConfigError
from planner.model.body import NEEDLE, RIGID_TUBE, body_model_for
from planner.model.kinematics import base2phantom_batch, kinematics_for
from planner.model.tube_tilt import segment_tilt
from planner.planning.phantom_sweep import WallPatch
from planner.world.clearance.collision import CollisionModel

WALL_RGB = (214, 96, 77)
"""Colour of the airway wall (the browser tests look for it in a screenshot)."""
CLEARANCE_SCALE = [[0.0, "rgb(180,0,0)"], [0.25, "rgb(250,170,0)"], [1.0, "rgb(30,110,200)"]]
"""Clearance colours from 0 mm (red) to :attr:`ViewSettings.clearance_max_mm` (blue)."""


@dataclass(frozen=True)
class ViewSettings:
    """How the plan is drawn."""

    face_budget: int = 60_000
    """Most airway faces in the file (the wall is decimated to it): 60k faces keep a 460k-face
    patient mesh's viewer a few MB."""
    max_frames: int = 90
    """Most knots drawn as animation frames (the insertion subsampled evenly; every sweep knot)."""
    tube_sides: int = 12
    """Facets around each tube of the robot."""
    wall_opacity: float = 0.3
    """Opacity of the airway wall (0 transparent, 1 opaque)."""
    clearance_max_mm: float = 3.0
    """Clearance at the blue end of the colour scale, mm."""

    def __post_init__(self):
        if not (isinstance(self.face_budget, int) and self.face_budget >= 100):
            raise ConfigError(f"face_budget must be an integer >= 100, got {self.face_budget!r}")
        if not (isinstance(self.max_frames, int) and self.max_frames >= 2):
            raise ConfigError(f"max_frames must be an integer >= 2, got {self.max_frames!r}")
        if not (isinstance(self.tube_sides, int) and 3 <= self.tube_sides <= 64):
            raise ConfigError(f"tube_sides must be an integer 3-64, got {self.tube_sides!r}")
        if not 0.0 < self.wall_opacity <= 1.0:
            raise ConfigError(f"wall_opacity must be in (0, 1], got {self.wall_opacity!r}")
        if not self.clearance_max_mm > 0:
            raise ConfigError(f"clearance_max_mm must be > 0, got {self.clearance_max_mm!r}")


@dataclass
class Scene:
    """Everything the viewer draws, phantom frame, mm."""

    wall_vertices_mm: np.ndarray
    """(V, 3) the decimated airway wall."""
    wall_faces: np.ndarray
    """(F, 3) int triangles of the decimated wall."""
    branches: list
    """[(name, points_mm (N, 3), confidence or None)] the centreline tree."""
    entry_mm: np.ndarray
    """(3,) where the robot enters."""
    target_mm: np.ndarray
    """(3,) the plan's target point."""
    target_name: str
    knot_labels: list
    """(K,) 'insertion k' / 'sweep k, jet on|off' of each drawn knot."""
    capsule_a_mm: np.ndarray
    """(K, M, 3) axis start of each capsule at each drawn knot."""
    capsule_b_mm: np.ndarray
    """(K, M, 3) axis end."""
    tube_radius_mm: np.ndarray
    """(M,) real radius of each capsule's part (body, needle or rigid tube)."""
    clearance_mm: np.ndarray
    """(K, M) exact FCL clearance of each capsule (inf when inactive, behind the entry plane)."""
    tip_mm: np.ndarray
    """(K, 3) needle tip."""
    tip_dir: np.ndarray
    """(K, 3) unit needle direction."""
    jet_mm: np.ndarray
    """(K, 3) where the jet lands (NaN where it is off or for an insertion knot)."""
    track_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(S, 3) the jet's landing track over the sweep (jet-on knots)."""
    patch_outline_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(P, 3) the swept wall patch's ellipse on its tangent plane (empty without a sweep)."""
    lesion: dict | None = None
    """{'centre_mm': (3,), 'radius_mm': float or None, 'name'} of the plan's lesion, if any."""
    title: str = ""


def decimate(mesh: trimesh.Trimesh, face_budget: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) faces of ``mesh`` with at most about ``face_budget`` faces
    (VTK's quadric decimation; the mesh itself when it is small enough)."""
    faces = np.asarray(mesh.faces, np.int64)
    if len(faces) <= face_budget:
        return np.asarray(mesh.vertices, float), faces
    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(mesh.vertices, float), deep=True))
    cells = vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(faces.ravel()), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    dec = vtkQuadricDecimation()
    dec.SetInputData(poly)
    dec.SetTargetReduction(1.0 - face_budget / len(faces))
    dec.Update()
    out = dec.GetOutput()
    v = vtk_to_numpy(out.GetPoints().GetData()).astype(float)
    f = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
    return v, f


def motion(plan) -> tuple[np.ndarray, tuple, list]:
    """Configurations (K, 2 + n) of every knot (insertion then sweep; n bends), the tube's tilt, and
    the labels."""
    rows, labels, tilt = [], [], (0.0, 0.0)
    for seg in plan.segments:
        k = seg.knots
        rows.append(np.column_stack([k["depth_mm"], k["roll_rad"], seg.bends()]))
        tilt = segment_tilt(k)
        jet = seg.jet
        labels += [f"{seg.kind} {i}" + (f", jet {'on' if jet[i] else 'off'}" if seg.kind == "sweep" else "")
                   for i in range(len(seg))]
    return np.vstack(rows), tilt, labels


def _drawn_knots(plan, max_frames: int) -> np.ndarray:
    """Indices (into the concatenated knots) drawn as frames: the insertion evenly subsampled
    (first and last kept), every sweep knot."""
    n_ins = sum(len(s) for s in plan.segments if s.kind == "insertion")
    n_all = sum(len(s) for s in plan.segments)
    n_sweep = n_all - n_ins
    room = max(2, max_frames - n_sweep)
    ins = np.unique(np.linspace(0, n_ins - 1, min(n_ins, room)).round().astype(int)) if n_ins else np.zeros(0, int)
    return np.concatenate([ins, np.arange(n_ins, n_all)]).astype(int)


def part_radius(robot, parts) -> np.ndarray:
    r = {NEEDLE: robot.needle_diameter_mm / 2, RIGID_TUBE: robot.rigid_tube_diameter_mm / 2}
    return np.array([r.get(p, robot.radius_mm) for p in parts])


def _sweep_track(plan, kin, E, tilt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sweep's jet landings (S, 3) on the patch's tangent plane, their jet flags (S,), and
    the patch outline (P, 3); empty arrays without a sweep."""
    sweep, patch = plan.segment("sweep"), (plan.target or {}).get("patch")
    if sweep is None or not patch:
        return np.zeros((0, 3)), np.zeros(0, bool), np.zeros((0, 3))
    P = WallPatch(tuple(patch["centre_mm"]), tuple(patch["normal"]), float(patch["a_mm"]),
                  float(patch["b_mm"])).plane2phantom()
    uv = np.asarray(sweep.knots["footprint_mm"], float)
    land = uv @ P[:3, :2].T + P[:3, 3]
    t = np.linspace(0, 2 * np.pi, 73)
    ell = np.column_stack([patch["a_mm"] * np.cos(t), patch["b_mm"] * np.sin(t)]) @ P[:3, :2].T + P[:3, 3]
    return land, sweep.jet, ell


def needle_tips(kin, Q: np.ndarray, E: np.ndarray, tilt) -> tuple[np.ndarray, np.ndarray]:
    """Needle tips (K, 3) and directions (K, 3) of configurations Q (K, 2 + n), phantom frame."""
    B = base2phantom_batch(E, Q[:, 0], Q[:, 1], *tilt)
    tips, dirs = np.empty((len(Q), 3)), np.empty((len(Q), 3))
    for i, (Bk, q) in enumerate(zip(B, Q)):
        p, d = kin.tip(*q[2:])
        tips[i], dirs[i] = Bk[:3, :3] @ p + Bk[:3, 3], Bk[:3, :3] @ d
    return tips, dirs


def scene(plan, phantom, robot, settings: ViewSettings = ViewSettings()) -> Scene:
    """The geometry of ``plan`` (an in-phantom plan) in ``phantom`` (the mesh it was planned in)
    for ``robot`` (the plan's robot), phantom frame, mm."""
    if plan.phantom is None:
        raise ConfigError("a bench plan has no airway to show: view a plan made in a phantom")
    E = np.asarray(plan.phantom["entry2phantom"], float).reshape(4, 4)
    kin = kinematics_for(robot)
    Q, tilt, labels = motion(plan)
    drawn = _drawn_knots(plan, settings.max_frames)
    caps = body_model_for(kin).capsules(Q[drawn], E, tilt_rad=tilt)
    clearance = CollisionModel.from_phantom(phantom).clearance(caps).clearance_mm
    tips, dirs = needle_tips(kin, Q[drawn], E, tilt)
    land, jet, outline = _sweep_track(plan, kin, E, tilt)
    n_ins = len(Q) - len(land)
    jet_mm = np.full((len(drawn), 3), np.nan)
    for i, k in enumerate(drawn):
        if k >= n_ins and jet[k - n_ins]:
            jet_mm[i] = land[k - n_ins]
    v, f = decimate(phantom.wall_mesh, settings.face_budget)
    branches = [(b.name, np.asarray(b.points_mm, float), getattr(b, "confidence", None)) for b in phantom.tree.branches]
    target = plan.target or {}
    return Scene(v, f, branches, E[:3, 3].copy(), np.asarray(target.get("point_mm", E[:3, 3]), float),
                 str(target.get("name", "target")), [labels[k] for k in drawn], caps.p0_mm, caps.p1_mm,
                 part_radius(robot, caps.parts), np.where(caps.active, clearance, np.inf), tips, dirs, jet_mm,
                 land[jet] if len(land) else land, outline, _lesion(plan),
                 f"{phantom.path.name} to {target.get('name', '?')}: min clearance "
                 f"{plan.certificate.get('min_clearance_mm', float('nan')):.2f} mm (certified "
                 f"{'ok' if plan.certificate.get('ok') else 'NOT ok'})")


def _lesion(plan) -> dict | None:
    """The plan's lesion ({centre_mm, radius_mm, name}) when it has one, else None."""
    les = getattr(plan, "lesion", None) or (plan.target or {}).get("lesion")
    if not isinstance(les, dict):
        return None
    centre = les.get("centre_mm", les.get("point_mm"))
    if centre is None:
        return None
    return {"centre_mm": np.asarray(centre, float), "radius_mm": les.get("radius_mm"), "name": les.get("name", "lesion")}


def tubes(a_mm: np.ndarray, b_mm: np.ndarray, radius_mm: np.ndarray, sides: int) -> tuple[np.ndarray, np.ndarray]:
    """Open cylinders around the axes ``a_mm -> b_mm`` (M, 3) of radii (M,): vertices (M * 2 *
    sides, 3) and triangles (M * 2 * sides, 3) (the same triangles for any axes of M tubes)."""
    d = b_mm - a_mm
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(n > 1e-12, d / np.where(n > 1e-12, n, 1.0), [0.0, 0.0, 1.0])
    ref = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(d, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(d, u)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = (np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * w[:, None]) * radius_mm[:, None, None]
    verts = np.stack([a_mm[:, None] + ring, b_mm[:, None] + ring], axis=1)  # (M, 2, sides, 3)
    M = len(a_mm)
    base = (np.arange(M) * 2 * sides)[:, None]
    s = np.arange(sides)[None]
    s1 = (s + 1) % sides
    lo0, lo1, hi0, hi1 = base + s, base + s1, base + sides + s, base + sides + s1
    tri = np.concatenate([np.stack([lo0, lo1, hi1], -1), np.stack([lo0, hi1, hi0], -1)], axis=1).reshape(-1, 3)
    return verts.reshape(-1, 3), tri


def _robot_at(sc: Scene, i: int, sides: int, cmax: float) -> dict:
    """The robot trace's data at drawn knot ``i``: tube vertices and their clearance intensity
    (an inactive capsule collapses onto its first end)."""
    active = np.isfinite(sc.clearance_mm[i])
    r = np.where(active, sc.tube_radius_mm, 0.0)
    b = np.where(active[:, None], sc.capsule_b_mm[i], sc.capsule_a_mm[i])
    v, _ = tubes(sc.capsule_a_mm[i], b, r, sides)
    c = np.repeat(np.where(active, np.minimum(sc.clearance_mm[i], cmax), cmax), 2 * sides)
    return {"x": v[:, 0], "y": v[:, 1], "z": v[:, 2], "intensity": c}


def _jet_at(sc: Scene, i: int) -> dict:
    if not np.all(np.isfinite(sc.jet_mm[i])):
        return {"x": [None], "y": [None], "z": [None]}
    p = np.stack([sc.tip_mm[i], sc.jet_mm[i]])
    return {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]}


def _static_traces(sc: Scene, settings: ViewSettings) -> list:
    """Airway wall, centreline tree with names, entry, target, lesion, patch and jet track."""
    v, f = sc.wall_vertices_mm, sc.wall_faces
    rgb = "rgb({},{},{})".format(*WALL_RGB)
    out = [go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], color=rgb,
                     opacity=settings.wall_opacity, name="airway wall", hoverinfo="skip", flatshading=False,
                     lighting={"ambient": 0.6, "diffuse": 0.6, "specular": 0.1})]
    xs, labels, mids = [], [], []
    for name, pts, conf in sc.branches:
        xs += [pts, np.full((1, 3), np.nan)]
        mids.append(pts[len(pts) // 2])
        labels.append(name if conf is None else f"{name} ({conf:.2f})" if isinstance(conf, float) else f"{name} ({conf})")
    line = np.vstack(xs) if xs else np.zeros((0, 3))
    out.append(go.Scatter3d(x=line[:, 0], y=line[:, 1], z=line[:, 2], mode="lines", name="centreline",
                            line={"color": "rgb(90,90,90)", "width": 2}, hoverinfo="skip"))
    mids = np.array(mids).reshape(-1, 3)
    out.append(go.Scatter3d(x=mids[:, 0], y=mids[:, 1], z=mids[:, 2], mode="text", text=labels, name="branch names",
                            textfont={"size": 10, "color": "rgb(40,40,40)"}, hoverinfo="text"))
    pts = [("entry", sc.entry_mm, "rgb(0,150,0)"), (f"target {sc.target_name}", sc.target_mm, "rgb(200,0,200)")]
    if sc.lesion is not None:
        pts.append((sc.lesion["name"], sc.lesion["centre_mm"], "rgb(120,60,0)"))
    for name, p, colour in pts:
        out.append(go.Scatter3d(x=[p[0]], y=[p[1]], z=[p[2]], mode="markers", name=name, hovertext=name,
                                marker={"size": 6, "color": colour}))
    for name, p, colour, width in (("wall patch", sc.patch_outline_mm, "rgb(200,0,200)", 3),
                                   ("jet track", sc.track_mm, "rgb(255,140,0)", 6)):
        if len(p):
            out.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines", name=name,
                                    line={"color": colour, "width": width}))
    return out


def _frames(sc: Scene, settings: ViewSettings, first: int) -> list:
    """One plotly frame per drawn knot, updating the robot, the jet and the tip marker (traces
    ``first``, ``first + 1``, ``first + 2``)."""
    out = []
    for i in range(len(sc.knot_labels)):
        tip = sc.tip_mm[i]
        out.append(go.Frame(name=str(i), traces=[first, first + 1, first + 2], data=[
            go.Mesh3d(**_robot_at(sc, i, settings.tube_sides, settings.clearance_max_mm)),
            go.Scatter3d(**_jet_at(sc, i)), go.Scatter3d(x=[tip[0]], y=[tip[1]], z=[tip[2]])]))
    return out


def _moving_traces(sc: Scene, settings: ViewSettings, i: int) -> list:
    """The robot (clearance-coloured tubes), the jet and the needle tip at drawn knot ``i``."""
    _, tri = tubes(sc.capsule_a_mm[i], sc.capsule_b_mm[i], sc.tube_radius_mm, settings.tube_sides)
    robot = go.Mesh3d(**_robot_at(sc, i, settings.tube_sides, settings.clearance_max_mm), i=tri[:, 0], j=tri[:, 1],
                      k=tri[:, 2], name="robot", colorscale=CLEARANCE_SCALE, cmin=0.0, cmax=settings.clearance_max_mm,
                      colorbar={"title": {"text": "clearance mm"}, "len": 0.5, "x": 0.98}, flatshading=True,
                      hovertemplate="clearance %{intensity:.2f} mm<extra>robot</extra>")
    tip = sc.tip_mm[i]
    return [robot, go.Scatter3d(**_jet_at(sc, i), mode="lines", name="jet", line={"color": "rgb(0,200,255)", "width": 8}),
            go.Scatter3d(x=[tip[0]], y=[tip[1]], z=[tip[2]], mode="markers", name="needle tip",
                         marker={"size": 3, "color": "black"})]


def _bounds(sc: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) of the scene box, mm: the wall with a small margin."""
    v = sc.wall_vertices_mm
    lo, hi = v.min(axis=0), v.max(axis=0)
    pad = 0.02 * float(np.max(hi - lo))
    return lo - pad, hi + pad


def tip_cameras(sc: Scene) -> list:
    """A plotly camera per drawn knot at the needle tip looking along the needle (scene
    coordinates: the box centre at 0, the longest side 1, as :func:`viewer_figure` lays it)."""
    lo, hi = _bounds(sc)
    centre, size = (lo + hi) / 2, float(np.max(hi - lo))
    out = []
    for p, d in zip(sc.tip_mm, sc.tip_dir):
        eye = (p - centre) / size
        look = eye + 0.02 * d
        up = np.cross(d, [1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.cross(d, [0.0, 1.0, 0.0])
        out.append({"eye": dict(zip("xyz", eye.tolist())), "center": dict(zip("xyz", look.tolist())),
                    "up": dict(zip("xyz", up.tolist())), "projection": {"type": "perspective"}})
    return out


def _controls(sc: Scene) -> tuple[list, list]:
    """(sliders, updatemenus): the knot slider, the wall-height clip slider; play/pause and the
    overview / needle-tip cameras."""
    still = {"mode": "immediate", "frame": {"duration": 0, "redraw": True}, "transition": {"duration": 0}}
    knots = {"active": 0, "currentvalue": {"prefix": "knot: "}, "pad": {"t": 40}, "x": 0.12, "len": 0.86, "steps": [
        {"label": lab, "method": "animate", "args": [[str(i)], still]} for i, lab in enumerate(sc.knot_labels)]}
    lo, hi = _bounds(sc)
    heights = np.linspace(lo[2] + 0.1 * (hi[2] - lo[2]), hi[2], 10)
    clip = {"active": len(heights) - 1, "currentvalue": {"prefix": "show the wall below z = ", "suffix": " mm"},
            "pad": {"t": 110}, "x": 0.12, "len": 0.5, "steps": [
                {"label": f"{h:.0f}", "method": "relayout", "args": [{"scene.zaxis.range": [float(lo[2]), float(h)]}]}
                for h in heights]}
    play = {"type": "buttons", "direction": "left", "x": 0.0, "y": 0.0, "xanchor": "left", "yanchor": "top",
            "buttons": [{"label": "play", "method": "animate",
                         "args": [None, {"frame": {"duration": 120, "redraw": True}, "fromcurrent": True,
                                         "transition": {"duration": 0}}]},
                        {"label": "pause", "method": "animate", "args": [[None], still]}]}
    last_ins = max((i for i, lab in enumerate(sc.knot_labels) if lab.startswith("insertion")), default=0)
    cams = {"type": "buttons", "direction": "down", "x": 0.0, "y": 1.0, "xanchor": "left", "yanchor": "top",
            "buttons": [{"label": "overview", "method": "relayout", "args": [{"scene.camera": _overview_camera()}]},
                        {"label": "needle tip view", "method": "relayout",
                         "args": [{"scene.camera": tip_cameras(sc)[last_ins]}]}]}
    return [knots, clip], [play, cams]


def _overview_camera() -> dict:
    return {"eye": {"x": 1.2, "y": 1.2, "z": 0.6}, "center": {"x": 0, "y": 0, "z": 0}, "up": {"x": 0, "y": 0, "z": 1},
            "projection": {"type": "perspective"}}


def viewer_figure(sc: Scene, settings: ViewSettings = ViewSettings()) -> go.Figure:
    """The plotly figure of a :class:`Scene`: static traces, then robot, jet and tip (the frames'
    traces), frames per drawn knot, the controls."""
    static = _static_traces(sc, settings)
    fig = go.Figure(data=static + _moving_traces(sc, settings, 0), frames=_frames(sc, settings, len(static)))
    lo, hi = _bounds(sc)
    size = float(np.max(hi - lo))
    axis = [{"range": [float(a), float(b)], "title": {"text": f"{n} mm"}} for n, a, b in zip("xyz", lo, hi)]
    sliders, menus = _controls(sc)
    fig.update_layout(title={"text": sc.title, "x": 0.5}, paper_bgcolor="white", margin={"l": 0, "r": 0, "t": 40, "b": 0},
                      scene={"xaxis": axis[0], "yaxis": axis[1], "zaxis": axis[2], "aspectmode": "manual",
                             "aspectratio": dict(zip("xyz", ((hi - lo) / size).tolist())), "camera": _overview_camera()},
                      sliders=sliders, updatemenus=menus, legend={"x": 0.0, "y": 0.85}, uirevision="espin")
    return fig


ERROR_HOOK = """<script>
window.espinErrors = [];
window.addEventListener('error', function (e) { window.espinErrors.push(String(e.message || e)); });
window.addEventListener('unhandledrejection', function (e) {
  // plotly rejects a superseded animation with no reason: not an error
  if (e.reason !== undefined) window.espinErrors.push(String(e.reason));
});
</script>"""
"""Put in the page's head: every uncaught error is kept, and shown in #espin-status."""

KNOT_SCRIPT = """
var gd = document.getElementById('{plot_id}');
var espinCameras = %s;
var espinLast = %d;
function espinStatus(text) {
  var el = document.getElementById('espin-status');
  el.textContent = text + (window.espinErrors.length ? ' errors: ' + window.espinErrors.join(' | ') : ' errors: none');
}
function espinKnot() {
  var m = /knot=(last|\\d+)/.exec(window.location.hash);
  if (!m) return 0;
  return m[1] === 'last' ? espinLast : Math.min(parseInt(m[1], 10), espinLast);
}
var espinCurrent = 0;
gd.on('plotly_animated', function () {
  var s = gd._fullLayout.sliders && gd._fullLayout.sliders[0];
  if (s) espinCurrent = s.active;
});
gd.on('plotly_buttonclicked', function (e) {
  if (e.button && e.button.label === 'needle tip view') {
    setTimeout(function () { Plotly.relayout(gd, {'scene.camera': espinCameras[espinCurrent]}); }, 0);
  }
});
function espinGo() {
  var k = espinKnot();
  var view = /view=tip/.test(window.location.hash);
  espinStatus('drawing knot=' + k);
  return Plotly.animate(gd, [String(k)], {mode: 'immediate', frame: {duration: 0, redraw: true}, transition: {duration: 0}})
    .then(function () { return Plotly.relayout(gd, {'sliders[0].active': k}); })
    .then(function () { espinCurrent = k; return view ? Plotly.relayout(gd, {'scene.camera': espinCameras[k]}) : null; })
    .then(function () { espinStatus('drawn knot=' + k); },
          function (e) { if (e !== undefined) window.espinErrors.push(String(e)); espinStatus('drawn knot=' + k); });
}
window.addEventListener('hashchange', espinGo);
espinGo();
"""
"""Run after the plot is made: open at ``#knot=N`` / ``#knot=last`` (and ``view=tip``; again
on every change of the fragment), keep
the tip-camera button on the current knot, and write what was drawn into #espin-status."""


def viewer_html(sc: Scene, settings: ViewSettings = ViewSettings()) -> str:
    """The whole viewer page (plotly.js inline: it opens with no network)."""
    fig = viewer_figure(sc, settings)
    script = KNOT_SCRIPT % (json_dumps(tip_cameras(sc)), len(sc.knot_labels) - 1)
    html = fig.to_html(include_plotlyjs=True, full_html=True, post_script=script, div_id="espin-view",
                       default_width="100%", default_height="100vh", config={"displaylogo": False})
    html = html.replace("<head>", "<head>\n<meta charset=\"utf-8\">\n<title>espin: " + _escape(sc.title) + "</title>\n"
                        + ERROR_HOOK, 1)
    return html.replace("<body>", "<body style=\"margin:0\">\n<div id=\"espin-status\" style=\"display:none\">"
                        "loading</div>", 1)


def json_dumps(obj) -> str:
    """JSON for embedding in a script (no '</' that could close the script element)."""
    return json.dumps(obj).replace("</", "<\\/")


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def airway_scene(phantom, settings: ViewSettings = ViewSettings()) -> Scene:
    """The airway alone (wall, named centreline, entry) as a :class:`Scene` with no robot."""
    v, f = decimate(phantom.wall_mesh, settings.face_budget)
    branches = [(b.name, np.asarray(b.points_mm, float), getattr(b, "confidence", None)) for b in phantom.tree.branches]
    none3 = np.zeros((0, 0, 3))
    entry = np.asarray(phantom.entry.origin_mm, float)
    return Scene(v, f, branches, entry, entry, "", [], none3, none3, np.zeros(0), np.zeros((0, 0)), np.zeros((0, 3)),
                 np.zeros((0, 3)), np.zeros((0, 3)), title=f"{phantom.path.name}: click the wall to plan there")


def airway_html(sc: Scene, body_html: str, script: str, settings: ViewSettings = ViewSettings()) -> str:
    """A page with the airway of ``sc`` (plotly.js inline), ``body_html`` above it and ``script``
    run once the plot exists (``{plot_id}`` is the plot's element id)."""
    traces = [t for t in _static_traces(sc, settings) if not str(t.name).startswith("target")]
    fig = go.Figure(data=traces)
    lo, hi = _bounds(sc)
    size = float(np.max(hi - lo))
    fig.update_layout(title={"text": sc.title, "x": 0.5}, margin={"l": 0, "r": 0, "t": 40, "b": 0},
                      scene={"aspectmode": "manual", "aspectratio": dict(zip("xyz", ((hi - lo) / size).tolist())),
                             "camera": _overview_camera()}, legend={"x": 0.0, "y": 0.9})
    html = fig.to_html(include_plotlyjs=True, full_html=True, post_script=script, div_id="espin-view",
                       default_width="100%", default_height="85vh", config={"displaylogo": False})
    html = html.replace("<head>", "<head>\n<meta charset=\"utf-8\">\n<title>espin serve</title>\n" + ERROR_HOOK, 1)
    return html.replace("<body>", "<body style=\"margin:0;font-family:sans-serif\">\n" + body_html, 1)
