"""Pictures of a phantom: the lumen, its centreline tree with branch names, entry and targets.

The views are anatomical, whatever the mesh's frame: up the page is up the trachea, the coronal
view is seen from the front (the patient's right on the viewer's left, as radiologists look at
a chest), the sagittal one from the patient's left (anterior on the left). The axis words come
from the phantom's patient frame (``phantom.frame``: LPS, +x the patient's left, +y posterior;
RAS, +x right, +y anterior; +z superior in both) when a sidecar or an image header declared
it, else from the anatomy (the side of the right main bronchus: an undeclared RAS file gets RAS
words); a mesh whose trachea does not run along z (a y-up glTF or CCF model) gets plain axis
names, since its frame is not a patient frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.lines import Line2D

from planner.core.errors import MeshError
from planner.figures.canvas import figure, save_png
from planner.world.airway.lobar_names import superior_axis
from planner.world.airway.patient_frame import decide_frame
from planner.world.geometry.polyline import unit
from planner.world.mesh.organ_wall import organ_sections
from planner.world.phantom import read_surface

GEN_COLOURS = ["#1b1b1b", "#c0392b", "#2874a6", "#229954", "#b9770e", "#7d3c98", "#5d6d7e", "#a04000"]
FRAME_WORDS = {"LPS": ("patient left", "posterior", "superior"), "RAS": ("patient right", "anterior", "superior")}
"""What +x, +y and +z point to in each patient frame."""


@dataclass(frozen=True)
class View:
    """One panel: mesh axes ``i`` (horizontal) and ``j`` (vertical), flipped where the
    anatomical view needs the axis to decrease to the right (or up)."""

    title: str
    i: int
    j: int
    flip_i: bool
    flip_j: bool
    xlabel: str
    ylabel: str
    zoom: bool = False


def figure_frame(phantom, tree) -> tuple[str, str]:
    """(patient frame the labels use, a note for the axis labels): the declared frame (no note),
    the one decided from the anatomy (noted "by the bronchi": a RAS file read without a sidecar
    gets RAS labels) or the assumed one (noted "assumed")."""
    pf = decide_frame(tree, phantom.frame, phantom.frame_source)
    return pf.name, {"anatomy": "by the bronchi", "assumed": "assumed"}.get(pf.source, "")


def anatomical_views(frame: str, superior: np.ndarray, note: str = "") -> list[View]:
    """The coronal, sagittal and zoomed coronal views of a mesh in patient ``frame`` whose (3,)
    ``superior`` direction (up the trachea) is known; ``note`` qualifies the frame's words."""
    up = superior_axis(superior)
    j = "xyz".index(up[1])
    flip_j = up[0] == "-"
    if j == 2 and frame.upper() in FRAME_WORDS:
        words = FRAME_WORDS[frame.upper()]
        # seen from the front: the patient's right on the left (LPS +x is left: x increases to
        # the right; RAS +x is right: flipped); from the left side: anterior on the left (LPS
        # +y is posterior: increases to the right; RAS +y is anterior: flipped)
        flip = frame.upper() == "RAS"
        by = f", {note}" if note else ""
        lab = [f"{a}_mm (+{a}: {w}{by if a != 'z' else ''})" for a, w in zip("xyz", words)]
        coronal = f"coronal, from the front: x ({words[0]}) - z (superior)"
        sagittal = f"sagittal, from the left: y ({words[1]}) - z (superior)"
        return [View(coronal, 0, 2, flip, flip_j, lab[0], lab[2]),
                View(sagittal, 1, 2, flip, flip_j, lab[1], lab[2]),
                View("coronal, bronchi (names to generation 3)", 0, 2, flip, flip_j, lab[0], lab[2], True)]
    # not a patient frame: up the trachea is up the page, the other two axes in their order
    i, k = [a for a in range(3) if a != j]
    lab = [f"{a}_mm" for a in "xyz"]
    lab[j] = f"{'xyz'[j]}_mm ({up}: up the trachea)"
    return [View(f"{'xyz'[i]} - {'xyz'[j]} (up the trachea)", i, j, False, flip_j, lab[i], lab[j]),
            View(f"{'xyz'[k]} - {'xyz'[j]} (up the trachea)", k, j, False, flip_j, lab[k], lab[j]),
            View("bronchi (names to generation 3)", i, j, False, flip_j, lab[i], lab[j], True)]


def render_phantom(phantom, out_path: str | Path, robot_diameter_mm: float = 5.0, title: str | None = None) -> Path:
    """Write a PNG with a coronal and a sagittal view of ``phantom`` (and a coronal zoom on the
    bronchi): the lumen as a translucent silhouette, the centreline coloured by generation,
    branch names (generation <= 3), the entry and its inward axis, and the suggested targets.
    Returns the path written."""
    tree = phantom.tree
    tri = phantom.mesh.triangles
    targets = tree.suggested_targets(robot_diameter_mm=robot_diameter_mm)
    fig = figure(figsize=(15, 8.5), dpi=110)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.1, 0.8, 1.6]})
    frame, note = figure_frame(phantom, tree)
    views = anatomical_views(frame, -unit(tree.branches[0].direction), note)
    bronchi = np.vstack([b.points_mm for b in tree.branches if b.generation >= 1] or [tree.branches[0].points_mm])
    for ax, v in zip(axes, views):
        _draw_view(ax, v, phantom, tree, tri, targets, bronchi)
    handles = [Line2D([], [], color=GEN_COLOURS[g], lw=2, label=f"generation {g}") for g in range(4)]
    handles.append(Line2D([], [], ls="", marker="*", color="#e67e22", mec="k", label=f"target (>= {robot_diameter_mm:g} mm)"))
    handles.append(Line2D([], [], ls="", marker="o", color="k", label="entry + inward axis"))
    axes[1].legend(handles=handles, loc="upper right", fontsize=7)
    n_faces = len(phantom.mesh.faces)
    fig.suptitle(title or f"{Path(phantom.path).name}: {len(tree.branches)} branches, {n_faces} faces, "
                 f"{len(targets)} targets for a {robot_diameter_mm:g} mm robot", fontsize=10)
    fig.tight_layout()
    return save_png(fig, Path(out_path))


def _draw_view(ax, v: View, phantom, tree, tri: np.ndarray, targets: list, bronchi: np.ndarray) -> None:
    """One panel: silhouette, centrelines (names on the zoom), entry, targets, limits, labels."""
    i, j = v.i, v.j
    # Silhouette: every triangle projected, drawn faintly; overlaps darken where the lumen is deep.
    ax.add_collection(PolyCollection(tri[:, :, [i, j]], facecolors="#9ecae1", edgecolors="none", alpha=0.05))
    for b in tree.branches:
        c = GEN_COLOURS[min(b.generation, len(GEN_COLOURS) - 1)]
        ax.plot(b.points_mm[:, i], b.points_mm[:, j], "-", color=c, lw=1.6 if b.generation < 3 else 1.1)
        if b.generation <= 3 and v.zoom:
            # mid-branch for the long ones; the tip for segmental stubs, which crowd at their junction
            m = b.points_mm[-1] if b.generation >= 3 else b.points_mm[len(b.points_mm) // 2]
            label = b.name + ("?" if b.confidence_level == "low" else "")  # a name espin is not sure of
            ax.annotate(label, (m[i], m[j]), fontsize=7, color=c, xytext=(3, 2), textcoords="offset points")
    e = phantom.entry
    ax.plot([e.origin_mm[i]], [e.origin_mm[j]], "o", color="k", ms=6)
    ax.annotate("", xy=(e.origin_mm[i] + 20 * e.axis[i], e.origin_mm[j] + 20 * e.axis[j]),
                xytext=(e.origin_mm[i], e.origin_mm[j]), arrowprops=dict(arrowstyle="->", color="k"))
    for t in targets:
        p = t["point_mm"]
        ax.plot([p[i]], [p[j]], "*", color="#e67e22", ms=7, mec="k", mew=0.4)
    lo, hi = phantom.mesh.bounds[0], phantom.mesh.bounds[1]
    pad = 5.0
    if v.zoom:
        lo, hi = bronchi.min(0) - 6.0, bronchi.max(0) + 6.0
        pad = 0.0
    xl, yl = (lo[i] - pad, hi[i] + pad), (lo[j] - pad, hi[j] + pad)
    ax.set_xlim(xl[::-1] if v.flip_i else xl)
    ax.set_ylim(yl[::-1] if v.flip_j else yl)
    ax.set_aspect("equal")
    ax.set_title(v.title, fontsize=9)
    ax.set_xlabel(v.xlabel)
    ax.set_ylabel(v.ylabel)
    ax.grid(alpha=0.2)


def render_organ_sections(mesh_path: str | Path, out_path: str | Path) -> Path:
    """Write a PNG of how an organ-wall model's airway is read (``planner.world.mesh.organ_wall``):
    the model's inside (tissue, grey) and the airway derived from it (blue: the cavity light, the
    solid tubes dark) in a section along the long axis through the cavity, across the ring run's
    middle, and across the solid tubes beyond its floor. MeshError when the model is a lumen."""
    mesh, *_ = read_surface(Path(mesh_path))
    sec = organ_sections(mesh)
    if sec is None:
        raise MeshError(f"{Path(mesh_path).name} is a lumen, not an organ-wall model: nothing to show")
    t, a, h = sec.tissue, sec.airway, sec.found.pitch_mm
    first, last = sec.found.run
    k = int(np.argmax(sec.cavity.sum(axis=(0, 1))))  # the long section through the cavity's middle
    floor = last if not sec.found.open_ends[1] else first
    beyond = floor + (1 if floor == last else -1) * int(round(2.5 * sec.found.wall_mm / h))
    up = 1 if sec.found.open_ends[1] else -1  # the long section drawn with the mouth at the top
    panels = [("along the long axis, the mouth up", t[::up, :, k], a[::up, :, k]),
              (f"across the rings, {0.5 * (last - first) * h:.0f} mm into the run", t[(first + last) // 2].T,
               a[(first + last) // 2].T),
              ("across the solid tubes, beyond the floor", t[beyond].T, a[beyond].T)]
    fig = figure(figsize=(12, 8), dpi=110)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1.3, 1.3]})
    for ax, (title, tis, air) in zip(axes, panels):
        img = np.ones(tis.shape + (3,))
        img[tis] = (0.72, 0.72, 0.72)
        img[air & ~tis] = (0.62, 0.80, 0.93)
        img[air & tis] = (0.16, 0.45, 0.70)
        ax.imshow(img, origin="lower", extent=(0, tis.shape[1] * h, 0, tis.shape[0] * h))
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("mm")
        ax.set_ylabel("mm")
    f = sec.found
    fig.suptitle(f"{Path(mesh_path).name}: an organ-wall model, read on {h:.2f} mm voxels in its principal frame\n"
                 f"grey: the inside of its surface (tissue); light blue: the cavity ({f.cavity_diameter_mm:.0f} mm, "
                 f"rings over {f.ring_run_mm:.0f} mm, wall {f.wall_mm:.1f} mm)\ndark blue: the solid tubes (and the "
                 "floor opened into them); all blue: the airway espin plans in", fontsize=9)
    fig.tight_layout()
    return save_png(fig, Path(out_path))
