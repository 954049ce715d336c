"""``python -m benchmarks.landmark_hits``: espin's branch names against the anatomical landmarks of
the five med-mpd-lidc patients (``$ESPIN_REAL_DATA/med-mpd-lidc/patientN``), per patient: the
``high`` landmarks that lie in the branch of their name, the ``high`` subtree points that lie in
the subtree of their lobe's name, and the confidence of every lobar name. The same checks as
tests/test_landmarks.py, printed as a table for a closing note or a new data set."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from planner.world.airway.locate import branch_at
from planner.world.phantom import load_phantom

LOBAR = ("RUL", "BI", "RML", "RLL", "LUL", "LLL")


def patient_hits(folder: Path) -> dict:
    """{'landmarks': (hit, of), 'subtree': (hit, of), 'confidence': {lobar name: level}} for one patient."""
    ph = load_phantom(folder / "bronchialTree.nii.gz")
    lm = json.loads((folder / "landmarks.json").read_text())
    high = [(n, v) for n, v in lm["landmarks"].items() if v["confidence"] == "high"]
    hit = sum(branch_at(ph.tree, np.asarray(v["point_mm"], float))[0].name == n for n, v in high)
    sub = [(n, v) for n, v in lm.get("subtree_points", {}).items() if v.get("confidence") == "high"]
    sub_hit = sum(n in [a.name for a in ph.tree.ancestors(branch_at(ph.tree, np.asarray(v["point_mm"], float))[0].name)]
                  for n, v in sub)
    return {"landmarks": (hit, len(high)), "subtree": (sub_hit, len(sub)),
            "confidence": {b.name: b.confidence_level for b in ph.tree.branches if b.name in LOBAR}}


def main() -> int:
    root = os.environ.get("ESPIN_REAL_DATA")
    if not root or not (Path(root) / "med-mpd-lidc").is_dir():
        print("set ESPIN_REAL_DATA to a real-airways folder with med-mpd-lidc/ (see tests/data/README.md)", file=sys.stderr)
        return 2
    for folder in sorted((Path(root) / "med-mpd-lidc").glob("patient*")):
        h = patient_hits(folder)
        print(f"{folder.name}: landmarks {h['landmarks'][0]}/{h['landmarks'][1]}, subtree {h['subtree'][0]}/{h['subtree'][1]}, "
              f"lobar confidence {h['confidence']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
