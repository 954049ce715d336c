"""``espin execute PLAN --port DEV|sim``: run a certified plan on the rig (the insertion stage pushes
the tube while the bends follow its measured depth, the sweep with the high voltage switched at the
plan's jet phases, the retraction at the end) and stop safely on any fault, with a JSON-lines log
of every cycle and a live progress line on a terminal.

Before the rig is read or any port opened (``--dry-run`` too), the plan file's certificate must
carry a digest that matches its content (exit 4 otherwise, one line naming ``espin check``), and
the executor re-runs every check that needs no mesh (:mod:`hw.run.setpoints`)."""

from __future__ import annotations

from pathlib import Path

from hw.bus.bus import Bus, probe
from hw.errors import BusChecksumError, BusTimeout, PortError
from hw.rig.rig import load_rig
from hw.run.executor import execute
from hw.run.progress import Progress
from hw.run.runlog import default_log_path
from planner.cli.common import print_json
from planner.core.errors import ConfigError
from planner.core.out_folder import check_writable
from planner.model.robot import load_robot
from planner.plan import load_plan

EXAMPLE = ("espin execute results/plan/plan.json --port sim --yes\n"
           "  espin execute plan.json --port /dev/ttyACM0 --rig my-rig.toml --stay   # leave the tube in\n"
           "  espin execute plan.json --port /dev/ttyACM0 --rig my-rig.toml --retract  # take it out\n"
           "  espin execute plan.json --port /dev/ttyACM0 --manual-insertion         # push the tube by hand")

COMMON_BAUDS = (1_000_000, 57_600, 115_200, 2_000_000, 3_000_000)
"""Bus rates tried when no servo answers at the rig's own (factory 57,600; espin's 1 Mbps)."""


def add_arguments(p) -> None:
    p.add_argument("plan", metavar="PLAN", help="plan file (espin.plan/1 JSON, or /2 for a 3-section robot) made by "
                                                "'espin plan'")
    p.add_argument("--port", required=True, metavar="DEV|sim",
                   help="serial device of the OpenCM 9.04 (e.g. /dev/ttyACM0, a /dev/pts/N of 'espin emulator'), "
                        "or 'sim' for an in-process emulator")
    p.add_argument("--protocol", type=int, choices=(1, 2), default=None,
                   help="Dynamixel protocol of the servos (default: rig.toml, shipped 1)")
    p.add_argument("--baud", type=int, default=None, help="bus baud rate (default: rig.toml, shipped 1000000)")
    p.add_argument("--rig", metavar="RIG_TOML", default=None, help="rig configuration (default: the shipped hw/data/rig.toml)")
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None,
                   help="robot.toml the plan was made for (default: the shipped 2-section robot; a 3-section plan "
                        "needs its own, e.g. planner/data/robot-3section.toml with hw/data/rig-3section.toml)")
    p.add_argument("--segments", default="insertion,sweep",
                   help="segment kinds to run, comma-separated (default insertion,sweep)")
    p.add_argument("--yes", action="store_true",
                   help="run unattended: no prompts (the tube taken to be at its home mark, high-voltage phases only "
                        "announced); needs the insertion stage for an insertion")
    p.add_argument("--manual-insertion", action="store_true",
                   help="push and pull the tube by hand at prompts even if rig.toml has a [stage]")
    p.add_argument("--retract", action="store_true",
                   help="only take the tube out: the plan's insertion backwards, from where the tube is")
    p.add_argument("--stay", action="store_true", help="leave the tube in at the end (no retraction)")
    p.add_argument("--no-progress", action="store_true", help="no live progress line (it is shown only on a terminal)")
    p.add_argument("--dry-run", action="store_true", help="check the plan against the rig and show what would be sent; "
                                                           "no port is opened")
    p.add_argument("--log", metavar="PATH", default=None,
                   help="JSON-lines log of every cycle (default results/execute/<plan>-<utc>.jsonl)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def rig_from_args(args):
    """The rig of --rig with --protocol/--baud applied (--port sim gets a slower read-back from
    the executor: hw.run.executor.SIM_TIMEOUT_S)."""
    rig = load_rig(args.rig)
    changes = {}
    if args.protocol is not None:
        changes["protocol"] = args.protocol
    if args.baud is not None:
        changes["baud"] = args.baud
    return rig.with_changes(**changes) if changes else rig


def check_port(port: str, rig) -> None:
    """A quick ping first, so a wrong baud or protocol is named before anything else happens."""
    try:
        with Bus(port, rig.baud, rig.protocol, timeout_s=0.05, retries=1) as bus:
            bus.transact(rig.ids[0], 0x01)
        return
    except (BusTimeout, BusChecksumError):
        pass
    others = [(b, p) for p in (rig.protocol, 3 - rig.protocol) for b in dict.fromkeys((rig.baud, *COMMON_BAUDS))]
    tried = [f"P{rig.protocol}@{rig.baud}"]
    for b, p in others[1:]:
        try:
            fb, fp = probe(port, rig.ids[:1], [b], [p], timeout_s=0.03)
        except PortError:
            tried.append(f"P{p}@{b}")
            continue
        raise ConfigError(f"no servo answers at protocol {rig.protocol}, {rig.baud} baud on {port}, "
                          f"but servo {rig.ids[0]} answers at protocol {fp}, {fb} baud: pass --protocol {fp} "
                          f"--baud {fb} (or fix rig.toml)")
    raise ConfigError(f"no servo {rig.ids} answers on {port} (tried {', '.join(tried)}); check the 12 V "
                      "supply, the cable, and that the OpenCM runs the espin pass-through sketch")


def run(args) -> int:
    kinds = tuple(s.strip() for s in args.segments.split(",") if s.strip())
    plan = load_plan(args.plan)
    rig = rig_from_args(args)
    robot = load_robot(args.robot)
    log_path = None if args.dry_run else Path(args.log) if args.log else default_log_path(args.plan)
    if log_path is not None:
        check_writable(log_path, "--log")  # before the port is opened or anything moves
    # the plan is checked (its digest required: a file changed since it was certified never
    # reaches the rig) before the port is opened, even to ping it
    ping = None if args.port == "sim" else (lambda: check_port(args.port, rig))
    progress = Progress(enabled=False if (args.no_progress or args.json) else None)
    summary = execute(plan, rig, robot, args.port, segments=kinds, yes=args.yes, dry_run=args.dry_run,
                      log_path=log_path, plan_path=args.plan, manual_insertion=args.manual_insertion,
                      retract=args.retract, stay=args.stay, progress=progress, retract_hint=_retract_hint(args),
                      require_digest=True, before_connect=ping)
    if args.json:
        print_json(summary)
    elif args.dry_run:
        print_dry_run(summary, rig)
    else:
        print(summary_line(summary))
    return 0


def _retract_hint(args) -> str:
    """The options a retraction command needs to reach the same rig (for the abort message)."""
    out = f" --port {args.port}"
    if args.rig:
        out += f" --rig {args.rig}"
    for opt in ("protocol", "baud"):
        if getattr(args, opt) is not None:
            out += f" --{opt} {getattr(args, opt)}"
    return out


def summary_line(s: dict) -> str:
    """The one line a completed run ends with."""
    stage = f", bends at most {s['max_bend_lead_mm']:.2f} mm ahead of the tube" if s.get("max_bend_lead_mm") is not None else ""
    jet = f", {s['jet_changes']} high-voltage switches" if s.get("jet_changes") else ""
    return (f"done: {s['stream_cycles']} cycles in {s['duration_s']:.2f} s, {s['late_cycles']} late (p99 "
            f"{s['late_ms_p99']:.2f} ms), max tracking error {s['max_tracking_error_ticks']} ticks{stage}{jet}; "
            f"log {s['log']}")


def print_dry_run(summary: dict, rig) -> None:
    stage = {"stage": f", the insertion stage (ID {summary['stage']}) moves the tube", "by hand": ", the tube by hand",
             "not moved": ""}[summary["tube"]]
    print(f"dry run: plan fits {rig.source} (protocol {rig.protocol}, IDs {rig.ids}{stage}, high voltage "
          f"{summary['hv']}, {rig.stream_rate_hz:g} Hz); nothing was sent")
    for s in summary["segments"]:
        a, b = s["pushed_mm"]
        tube = f", tube mark {a:.0f} -> {b:.0f} mm" if s["kind"] != "sweep" else ""
        print(f"  {s['kind']} {s['part'][0]}/{s['part'][1]} (jet {'on' if s['jet'] else 'off'}): {s['setpoints']} "
              f"setpoints over {s['duration_s']:.2f} s, ticks {s['ticks_min']}..{s['ticks_max']}, max bend rate "
              f"{max(s['max_bend_rate_deg_s']):.1f} deg/s{tube}"
              + (f", {s['operator_prompts']} operator prompts" if s["operator_prompts"] else ""))
    for w in summary.get("warnings", []):
        print(f"  warning: {w}")
