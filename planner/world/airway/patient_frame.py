"""The patient frame of a phantom and how it was decided: LPS (+x the patient's left, +y
posterior, +z superior) or RAS (+x right, +y anterior, +z superior).

- declared: an image header (NIfTI is RAS by its convention, NRRD says its ``space``) or the
  sidecar's ``frame``; the anatomy is checked against it (one warning line from the names when
  the right main bronchus lies on the frame's left);
- decided from the anatomy, when the file says nothing (STL, OBJ, PLY, glTF, ...): superior is
  up the trachea and must be +z; the patient's right is the side of the right main bronchus (the
  shorter, steeper, wider one): +x says RAS, -x says LPS; the RML and the lingula must then
  point anterior in that frame (-y in LPS, +y in RAS), else the mesh may be mirrored;
- assumed (LPS, the default of 3D Slicer and the generator) when the anatomy cannot decide: no
  main bronchi told apart with confidence, a trachea not along z, bronchi not across x, or the
  RML and lingula pointing posterior. An assumed frame gives no patient words (left, anterior).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.world.airway.lobar_names import confidence_level, superior_axis
from planner.world.geometry.polyline import unit

ANTERIOR_Y = {"LPS": -1.0, "RAS": 1.0}
"""The sign of y that points anterior in each frame."""
RIGHT_X = {"LPS": -1.0, "RAS": 1.0}
"""The sign of x that points to the patient's right in each frame."""
DECLARED = {"header": "declared by the image header", "sidecar": "declared by the sidecar"}


@dataclass(frozen=True)
class PatientFrame:
    """Which way the patient's axes point in a phantom's coordinates, and why espin thinks so."""

    name: str
    """'LPS' or 'RAS'."""
    source: str
    """'header' or 'sidecar' (declared), 'anatomy' (decided from the bronchi) or 'assumed'."""
    evidence: str
    """One clause saying how it was decided (numbers included)."""

    @property
    def known(self) -> str | None:
        """The frame's name when it was declared or decided from the anatomy; None when only
        assumed (then no patient words are given)."""
        return None if self.source == "assumed" else self.name

    def how(self) -> str:
        """'declared by the image header', 'decided from the anatomy', 'assumed' (the words)."""
        return DECLARED.get(self.source, "decided from the anatomy" if self.source == "anatomy" else "assumed")

    def to_dict(self) -> dict:
        return {"name": self.name, "source": self.source, "how": self.how(), "evidence": self.evidence}


def patient_frame(phantom) -> PatientFrame:
    """The PatientFrame of a loaded Phantom (its declared ``frame``/``frame_source`` and its tree)."""
    return decide_frame(phantom.tree, phantom.frame, phantom.frame_source)


def decide_frame(tree, frame: str = "LPS", frame_source: str = "default") -> PatientFrame:
    """The PatientFrame of an AirwayTree whose file declared ``frame`` from ``frame_source``
    ('header', 'sidecar'; anything else: not declared)."""
    anatomy, evidence = anatomy_frame(tree)
    if frame_source in DECLARED:
        said = (f"the anatomy cannot check it ({evidence})" if anatomy is None else
                f"the anatomy agrees ({evidence})" if anatomy == frame.upper() else
                f"the anatomy says {anatomy} ({evidence})")
        return PatientFrame(frame.upper(), frame_source, said)
    if anatomy is None:
        return PatientFrame(frame.upper() if frame.upper() in RIGHT_X else "LPS", "assumed",
                            f"the file declares no frame and the anatomy cannot tell: {evidence}")
    return PatientFrame(anatomy, "anatomy", evidence)


def anatomy_frame(tree) -> tuple[str | None, str]:
    """(the frame the bronchi say, or None, and the evidence in words)."""
    names = set(tree.names())
    if not {"Trachea", "RMB", "LMB"} <= names:
        return None, "no main bronchi named"
    rmb, lmb = tree.branch("RMB"), tree.branch("LMB")
    if confidence_level(rmb.name_confidence) == "low":
        return None, f"the right main bronchus is not clear (confidence {rmb.name_confidence:.2f})"
    superior = -unit(tree.branches[0].direction)
    up = superior_axis(superior)
    if up != "+z":
        return None, f"the trachea runs along {up}, not z"
    right = _end(rmb) - _end(lmb)
    right = unit(right - (right @ superior) * superior)
    if abs(right[0]) < 0.7:
        return None, f"the main bronchi part along ({', '.join(f'{v:+.2f}' for v in right)}), not x"
    frame = "RAS" if right[0] > 0 else "LPS"
    said = (f"superior +z (up the trachea); the right main bronchus (the shorter, wider, steeper: "
            f"{rmb.length_mm:.0f} vs {lmb.length_mm:.0f} mm, {2 * rmb.mean_radius_mm:.1f} vs "
            f"{2 * lmb.mean_radius_mm:.1f} mm across) towards {'+x' if right[0] > 0 else '-x'}")
    ant = [unit(tree.branch(n).direction) for n in ("RML", "Lingula") if n in names]
    if not ant:
        return frame, said + "; no RML or lingula to check anterior by"
    y = float(np.mean([a[1] for a in ant]))
    which = " and ".join(n for n in ("RML", "Lingula") if n in names)
    if y * ANTERIOR_Y[frame] <= 0:
        return None, (said + f", but the {which} point{'s' if len(ant) == 1 else ''} towards {'+y' if y > 0 else '-y'}, "
                      f"posterior in {frame}: a mirrored mesh?")
    return frame, said + f"; the {which} point{'s' if len(ant) == 1 else ''} anterior ({'+y' if y > 0 else '-y'})"


def _end(b) -> np.ndarray:
    """(3,) the end of a branch's core, mm."""
    return b.points_mm[max(b.core[1] - 1, 0)]
