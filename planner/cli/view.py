"""``espin view PLAN``: the plan in 3D as one HTML file that opens offline (plotly.js inside), or
with ``--slicer DIR`` as files 3D Slicer opens over the patient's images."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from planner.cli.common import add_robot_option, robot_from_args
from planner.core.atomic import atomic_write_text
from planner.core.errors import ConfigError, PlanFileError
from planner.plan import load_plan
from planner.world.phantom import load_phantom

EXAMPLE = ("espin view results/plan/plan.json                  # writes results/plan/view.html\n"
           "  espin view plan.json --out plan.html --faces 30000\n"
           "  espin view plan.json --slicer slicer/           # models and markups for 3D Slicer")


def add_arguments(p) -> None:
    p.add_argument("plan", metavar="PLAN", help="plan file (espin.plan/1 JSON, /2 for 3 sections: pass its --robot) made in a phantom")
    p.add_argument("--out", metavar="FILE.html", default=None, help="the viewer page (default: view.html beside PLAN)")
    p.add_argument("--phantom", metavar="MESH", default=None, help="the phantom mesh, if it moved since planning")
    p.add_argument("--faces", metavar="N", type=int, default=None,
                   help="most airway faces drawn (the wall is decimated to it; default 60000)")
    p.add_argument("--slicer", metavar="DIR", default=None,
                   help="write the robot at chosen knots and the needle path (.vtp) and the centreline, entry "
                        "and target (.mrk.json) into DIR, in the frame of the phantom file (and the HTML page only when --out is given)")
    p.add_argument("--knots", metavar="K,K,...", default=None,
                   help="with --slicer: the knots whose body is written (indices over the insertion then the sweep; "
                        "'last' for the final one; default: first, middle, last of the insertion)")
    add_robot_option(p)


def plan_phantom(plan, phantom_path: str | None):
    """The phantom ``plan`` was made in (its recorded path, or ``phantom_path``), opened at the
    plan's entry; PlanFileError when it is missing or not the same file."""
    if plan.phantom is None:
        raise PlanFileError("a bench plan has no phantom to show: view a plan made with --phantom")
    path = Path(phantom_path or plan.phantom["path"])
    if not path.is_file():
        raise PlanFileError(f"phantom {path} not found; pass --phantom MESH (the mesh the plan was made for)")
    phantom = load_phantom(path)
    if phantom.sha256 != plan.phantom["sha256"]:
        raise PlanFileError(f"phantom {path.name} is not the one planned in (sha256 {phantom.sha256[:12]} vs "
                            f"{plan.phantom['sha256'][:12]}); pass --phantom MESH")
    E = np.asarray(plan.phantom["entry2phantom"], float).reshape(4, 4)
    if not (np.allclose(phantom.entry.origin_mm, E[:3, 3], atol=1e-6) and np.allclose(phantom.entry.axis, E[:3, 2],
                                                                                         atol=1e-6)):
        phantom = load_phantom(path, entry=(E[:3, 3], E[:3, 2]))  # planned with --entry: open the same cap
    return phantom


def run(args) -> int:
    # plotly and VTK's decimation are imported only when a view is drawn
    from planner.figures import slicer, view3d

    plan = load_plan(args.plan)
    robot = robot_from_args(args)
    if plan.robot.get("sha256") != robot.sha256:
        print(f"espin view: note: the plan was made for another robot.toml (sha256 {plan.robot.get('sha256', '')[:12]}); "
              "drawn with this one", file=sys.stderr)
    phantom = plan_phantom(plan, args.phantom)
    if args.slicer:
        written = slicer.write_slicer(plan, phantom, robot, Path(args.slicer), args.knots)
        print(f"3D Slicer files of {Path(args.plan).name} ({phantom.frame} frame of {phantom.path.name}) in "
              f"{args.slicer}: {', '.join(p.name for p in written)}")
        if not args.out:
            return 0
    settings = view3d.ViewSettings(**({} if args.faces is None else {"face_budget": args.faces}))
    sc = view3d.scene(plan, phantom, robot, settings)
    out = Path(args.out) if args.out else Path(args.plan).with_name("view.html")
    if out.suffix.lower() not in (".html", ".htm"):
        raise ConfigError(f"--out {out}: the viewer is an HTML page; name it FILE.html")
    atomic_write_text(out, view3d.viewer_html(sc, settings))
    size_mb = out.stat().st_size / 1e6
    print(f"3D view of {Path(args.plan).name}: {out} ({size_mb:.1f} MB, {len(sc.wall_faces)} wall faces, "
          f"{len(sc.knot_labels)} knots; opens offline)")
    return 0
