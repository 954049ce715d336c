"""``python -m benchmarks.design_cohorts LABEL=DESIGNS_CSV ... --out DIR``: the reach of each design
on each cohort, side by side: one table (``reach.md``) and one figure (``reach.png``) of the share
of each named target reached, per design and cohort, with the counts and the misses by reason.

Each argument is a cohort's label and an ``espin design`` ``designs.csv``; a design is told by
its varied fields (sections, plane offset, section length). The rows of both cohorts keep
``espin design``'s reasons: ``no_clear_pose`` and ``no_push_at_resolution`` are proofs at the
push search's resolution, ``tight_at_resolution`` and ``solver_failed`` are not."""

from __future__ import annotations

import argparse
import csv
import sys
from collections import Counter
from pathlib import Path

from matplotlib import colormaps

from planner.core.atomic import atomic_write_text
from planner.figures.canvas import figure as new_figure
from planner.figures.canvas import save_png

TARGETS = ("RMB", "LMB", "BI", "RUL", "RML", "RLL", "LUL", "LLL")
LOBAR = ("RUL", "RML", "RLL", "LUL", "LLL")


def design_label(row: dict) -> str:
    """'2 sections, planes 0°, 35 mm' from a designs.csv row (the fields it varies or keeps)."""
    n = row.get("n_sections") or "2"
    return f"{n} sections, planes {float(row['section_plane_offset_deg']):g}°, {float(row['section_length_mm']):g} mm"


def reach_table(cohorts: dict[str, list[dict]]) -> list[dict]:
    """One entry per (cohort, design): trees, per-target (reached, of), lobar (reached, of), misses by reason."""
    out = []
    for cohort, rows in cohorts.items():
        for design in sorted({design_label(r) for r in rows}):
            mine = [r for r in rows if design_label(r) == design and r["target"] in TARGETS]
            per = {t: (sum(r["reachable"] == "true" for r in mine if r["target"] == t),
                       sum(r["target"] == t for r in mine)) for t in TARGETS}
            lobar = tuple(sum(per[t][k] for t in LOBAR) for k in (0, 1))
            misses = Counter(r["reason"] or "?" for r in mine if r["reachable"] != "true")
            out.append({"cohort": cohort, "design": design, "trees": len({r["phantom"] for r in mine}),
                        "per": per, "lobar": lobar, "misses": dict(misses)})
    return out


def markdown(table: list[dict]) -> str:
    head = "| cohort | design | trees | " + " | ".join(TARGETS) + " | lobar | misses |\n"
    head += "|---" * (len(TARGETS) + 5) + "|\n"
    lines = []
    for e in table:
        cells = [f"{a}/{b}" for a, b in (e["per"][t] for t in TARGETS)]
        a, b = e["lobar"]
        misses = ", ".join(f"{k} {v}" for k, v in sorted(e["misses"].items()))
        lines.append(f"| {e['cohort']} | {e['design']} | {e['trees']} | " + " | ".join(cells)
                     + f" | **{a}/{b} ({100 * a / max(b, 1):.0f} %)** | {misses} |")
    return head + "\n".join(lines) + "\n"


def figure(table: list[dict], path: Path) -> None:
    """Grouped bars: the share of each target (and of the lobar bronchi) reached, one bar per (cohort, design)."""
    names = list(TARGETS) + ["lobar"]
    fig = new_figure((10, 5.6), dpi=110)
    ax = fig.add_subplot()
    width = 0.8 / max(len(table), 1)
    colours = colormaps["tab10"]
    for k, e in enumerate(table):
        fr = [a / b if b else 0.0 for a, b in (list(e["per"][t] for t in TARGETS) + [e["lobar"]])]
        x = [i + (k - (len(table) - 1) / 2) * width for i in range(len(names))]
        hatch = "//" if e["cohort"] != table[0]["cohort"] else None
        ax.bar(x, [100 * f for f in fr], width, label=f"{e['cohort']}: {e['design']} ({e['trees']} trees)",
               color=colours(k % 10), hatch=hatch, edgecolor="white")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("targets reached (%)")
    ax.set_ylim(0, 105)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2, frameon=False)
    ax.set_title("reach per target: real trees beside generated phantoms")
    fig.tight_layout()
    save_png(fig, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.design_cohorts", description=__doc__.splitlines()[0])
    p.add_argument("cohorts", nargs="+", metavar="LABEL=DESIGNS_CSV")
    p.add_argument("--out", type=Path, required=True, help="folder for reach.md and reach.png")
    p.add_argument("--exclude", default="", metavar="NAME,...", help="phantom file names to leave out of every cohort")
    args = p.parse_args(argv)
    cohorts: dict[str, list[dict]] = {}
    left_out = {n for n in args.exclude.split(",") if n}
    for spec in args.cohorts:
        label, _, path = spec.partition("=")
        if not path or not Path(path).is_file():
            print(f"design_cohorts: {spec!r}: give LABEL=PATH to an espin design designs.csv", file=sys.stderr)
            return 2
        with open(path, newline="") as f:
            cohorts.setdefault(label, []).extend(r for r in csv.DictReader(f) if r["phantom"] not in left_out)
    table = reach_table(cohorts)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "reach.md", markdown(table))
    figure(table, args.out / "reach.png")
    print(markdown(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
