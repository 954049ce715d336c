"""The generator's calibrated anatomy: fitted to measured trees, kept as data.

:func:`fit_anatomy` turns the morphometry tables of a cohort of real trees (the rows
``espin phantom stats`` writes, :mod:`planner.world.morphometry`) into the parameters the
calibrated generator (:mod:`planner.world.generator.calibrated`) draws from:

- the trachea: length, diameter, the direction of its chord down the body (its tilt to the body
  axis), the bow of its centreline off the chord and the direction of that bow;
- per named bronchus of :data:`TREE` measured in at least :data:`MIN_TREES` trees: its mean
  direction in the LPS patient frame and the RMS angle of the trees' directions about it (so the
  angles from the parent and from the entry axis follow), its length and diameter; a bronchus
  measured in fewer trees keeps only its angle from the parent (the segmental bronchi of the same
  lobe pooled);
- the variants: the share of trees whose bronchus intermedius trifurcates.

Each scalar is ``{median, sd, min, max, n}`` (mm or deg). :func:`write_anatomy` writes the TOML
(``planner/data/generator_anatomy.toml`` is the shipped one), :func:`load_anatomy` reads it back.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import tomli_w

from planner.core.atomic import atomic_write_text
from planner.core.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ANATOMY_FORMAT = "espin.generator_anatomy/1"
SHIPPED_ANATOMY = Path(__file__).resolve().parents[2] / "data" / "generator_anatomy.toml"
"""The calibrated anatomy the generator reads by default."""
TREE = (("RMB", "Trachea"), ("LMB", "Trachea"), ("RUL", "RMB"), ("BI", "RMB"), ("RML", "BI"), ("RLL", "BI"),
        ("LUL", "LMB"), ("LLL", "LMB"), ("RUL_apical", "RUL"), ("RUL_anterior", "RUL"), ("LUL_upper", "LUL"),
        ("Lingula", "LUL"), ("LLL_superior", "LLL"), ("LLL_basal", "LLL"))
"""(name, parent) of every branch of generations 1-3 the calibrated generator draws, parents first."""
TRIFURCATION_NAME = "BI.3"
"""The third daughter of a trifurcating bronchus intermedius (the superior segment of the RLL, B6)."""
MIN_TREES = 3
"""A bronchus gets its own direction only when this many trees name it with high confidence."""
PROVENANCE = ("medians and spreads measured by espin phantom stats on six patient CT trees "
              "(five med-mpd-lidc label maps, LIDC-IDRI 0066)")


def scalar(v) -> dict:
    """{median, sd, min, max, n} of the finite values ``v`` (sd with n-1; 0 for one value)."""
    a = np.asarray([float(x) for x in v if x not in (None, "") and math.isfinite(float(x))], float)
    if not len(a):
        raise ConfigError("no measured values to calibrate from: measure real trees with espin phantom stats first")
    return {"median": round(float(np.median(a)), 3), "sd": round(float(a.std(ddof=1)) if len(a) > 1 else 0.0, 3),
            "min": round(float(a.min()), 3), "max": round(float(a.max()), 3), "n": int(len(a))}


def mean_direction(vectors: np.ndarray) -> tuple[list, float]:
    """(the unit mean of the unit rows of ``vectors`` (N, 3), the RMS angle of the rows about it, deg)."""
    v = np.asarray(vectors, float)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    m = v.mean(axis=0)
    m = m / np.linalg.norm(m)
    ang = np.degrees(np.arccos(np.clip(v @ m, -1.0, 1.0)))
    return [round(float(x), 4) for x in m], round(float(np.sqrt(np.mean(ang ** 2))), 3)


def _dirs(rows: list, prefix: str) -> np.ndarray:
    return np.asarray([[float(r[f"{prefix}{a}_lps"]) for a in "xyz"] for r in rows], float)


def fit_anatomy(branches: list[dict], trees: list[dict]) -> dict:
    """The calibrated anatomy (a TOML-ready dict) of a cohort's branch and tree rows."""
    if not trees:
        raise ConfigError("no trees to calibrate from: measure real trees with espin phantom stats first")
    chord, chord_sd = mean_direction(_dirs(trees, "trachea_"))
    bowed = [t for t in trees if any(float(t[f"bow_{a}_lps"]) for a in "xyz")]
    bow, bow_sd = mean_direction(_dirs(bowed, "bow_")) if bowed else ([1.0, 0.0, 0.0], 0.0)
    out = {"format": ANATOMY_FORMAT, "provenance": PROVENANCE, "trees": len(trees),
           "trachea": {"length_mm": scalar(t["trachea_length_mm"] for t in trees),
                       "diameter_mm": scalar(t["trachea_diameter_mm"] for t in trees),
                       "bow_mm": scalar(t["trachea_bow_mm"] for t in trees),
                       "tilt_deg": scalar(t["trachea_tilt_deg"] for t in trees),
                       "direction_lps": chord, "direction_sd_deg": chord_sd,
                       "bow_direction_lps": bow, "bow_direction_sd_deg": bow_sd},
           "branches": {}, "segmental": {}}
    for name, parent in TREE + ((TRIFURCATION_NAME, "BI"),):
        rows = [r for r in branches if r["branch"] == name]
        entry = {"parent": parent}
        if len(rows) >= MIN_TREES:
            d, sd = mean_direction(_dirs(rows, "dir_"))
            entry.update(direction_lps=d, direction_sd_deg=sd, length_mm=scalar(r["length_mm"] for r in rows),
                         diameter_mm=scalar(r["diameter_mm"] for r in rows),
                         angle_from_parent_deg=scalar(r["angle_from_parent_deg"] for r in rows))
        out["branches"][name] = entry
    for lobe in sorted({r["parent"] for r in branches if r.get("level") == "segmental"}):
        rows = [r for r in branches if r.get("level") == "segmental" and r["parent"] == lobe]
        out["segmental"][lobe] = {k: scalar(r[k] for r in rows) for k in ("angle_from_parent_deg", "length_mm",
                                                                           "diameter_mm")}
    bi = [int(float(t["bi_daughters"])) for t in trees if t.get("bi_daughters") not in (None, "")]
    out["variants"] = {"bi_trifurcation_share": round(sum(n >= 3 for n in bi) / len(bi), 3) if bi else 0.0,
                       "bi_trees": len(bi)}
    return out


def write_anatomy(path: str | Path, anatomy: dict) -> Path:
    """Write ``anatomy`` as TOML with its provenance and the command that re-fits it, atomically."""
    head = (f"# The phantom generator's calibrated anatomy: {PROVENANCE}.\n"
            "# Lengths and diameters mm, angles deg, directions unit vectors in the LPS patient frame.\n"
            "# Re-fit (docs/phantoms.md): espin phantom stats results/morphometry/real.csv "
            "--calibrate planner/data/generator_anatomy.toml\n")
    return atomic_write_text(path, head + tomli_w.dumps(anatomy))


def load_anatomy(path: str | Path | None = None) -> dict:
    """The calibrated anatomy at ``path`` (default :data:`SHIPPED_ANATOMY`); ConfigError when it
    is missing or of another format."""
    p = Path(path) if path is not None else SHIPPED_ANATOMY
    if not p.is_file():
        raise ConfigError(f"no calibrated anatomy {p}: write it with espin phantom stats REAL... --calibrate {p}")
    d = tomllib.loads(p.read_text())
    if d.get("format") != ANATOMY_FORMAT:
        raise ConfigError(f"{p} is not a calibrated anatomy (format {d.get('format')!r}, want {ANATOMY_FORMAT!r})")
    return d
