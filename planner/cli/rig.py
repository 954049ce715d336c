"""``espin execute``, ``espin emulator``, ``espin calibrate``: the rig at the command line."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from planner.cli.common import add_command, print_json
from planner.core.errors import ConfigError


def register(sub) -> None:
    p = add_command(sub, "execute", "stream a certified plan to the servos (or the emulator) and stop safely on any fault",
                    "espin execute results/plan/plan.json --port sim --yes\n"
                    "  espin execute plan.json --port /dev/ttyACM0 --rig my-rig.toml --segments sweep")
    p.add_argument("plan", metavar="PLAN", help="plan file (espin.plan/1 JSON) made by 'espin plan'")
    p.add_argument("--port", required=True, metavar="DEV|sim",
                   help="serial device of the OpenCM 9.04 (e.g. /dev/ttyACM0, a /dev/pts/N of 'espin emulator'), "
                        "or 'sim' for an in-process emulator")
    p.add_argument("--protocol", type=int, choices=(1, 2), default=None,
                   help="Dynamixel protocol of the servos (default: rig.toml, shipped 1)")
    p.add_argument("--baud", type=int, default=None, help="bus baud rate (default: rig.toml, shipped 1000000)")
    p.add_argument("--rig", metavar="RIG_TOML", default=None, help="rig configuration (default: the shipped hw/data/rig.toml)")
    p.add_argument("--segments", default="insertion,sweep",
                   help="segment kinds to run, comma-separated (default insertion,sweep)")
    p.add_argument("--yes", action="store_true", help="run unattended: no operator prompt at insertion depth steps")
    p.add_argument("--dry-run", action="store_true", help="check the plan against the rig and show what would be sent; "
                                                           "no port is opened")
    p.add_argument("--log", metavar="PATH", default=None,
                   help="JSON-lines log of every cycle (default results/execute/<plan>-<utc>.jsonl)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=run_execute)

    e = add_command(sub, "emulator", "MX-28 servos on a pseudo-terminal: prints its /dev/pts path, runs until Ctrl-C",
                    "espin emulator --protocol 1        # then: espin execute plan.json --port /dev/pts/N\n"
                    "  espin emulator --fault mute:2@5   # servo 2 falls silent after 5 s")
    from hw.emulator import add_emulator_arguments

    add_emulator_arguments(e)
    e.set_defaults(func=run_emulator)

    c = add_command(sub, "calibrate", "fit zero, gain and backlash per section from (ticks, measured bend deg) pairs; "
                                      "write rig.toml",
                    "espin calibrate --csv pairs.csv --out my-rig.toml\n"
                    "  (CSV header: section,ticks,bend_deg[,approach]; without --csv the pairs are typed in)")
    c.add_argument("--rig", metavar="RIG_TOML", default=None, help="rig to start from (default: the shipped hw/data/rig.toml)")
    c.add_argument("--robot", metavar="ROBOT_TOML", default=None, help="robot model (default: the shipped robot.toml)")
    c.add_argument("--csv", metavar="FILE", default=None, help="pairs from a CSV file instead of typing them")
    c.add_argument("--out", metavar="RIG_TOML", default="rig.toml", help="where to write the calibrated rig (default ./rig.toml)")
    c.add_argument("--json", action="store_true", help="print the fits as one JSON object")
    c.set_defaults(func=run_calibrate)


# ---- execute ------------------------------------------------------------------------------------
def run_execute(args) -> int:
    from hw.bus import Bus, BusChecksumError, BusTimeout, PortError, probe
    from hw.executor import default_log_path, execute
    from hw.rig import load_rig
    from planner.model.robot import load_robot
    from planner.plan import load_plan

    kinds = tuple(s.strip() for s in args.segments.split(",") if s.strip())
    plan = load_plan(args.plan)
    rig = load_rig(args.rig)
    changes = {}
    if args.protocol is not None:
        changes["protocol"] = args.protocol
    if args.baud is not None:
        changes["baud"] = args.baud
    if changes:
        rig = rig.with_changes(**changes)
    if args.port == "sim" and rig.timeout_s < 0.05:
        # the in-process emulator shares this computer's CPU with the executor, and a busy OS can
        # pause it for tens of ms, which real servos never do: allow it 50 ms per read-back
        rig = rig.with_changes(timeout_s=0.05)
    robot = load_robot()
    log_path = None if args.dry_run else Path(args.log) if args.log else default_log_path(args.plan)
    if not args.dry_run and args.port != "sim":
        # a quick ping first, so a wrong baud or protocol is named before anything else happens
        try:
            with Bus(args.port, rig.baud, rig.protocol, timeout_s=0.05, retries=1) as bus:
                bus.transact(rig.ids[0], 0x01)
        except (BusTimeout, BusChecksumError):
            others = [(b, p) for p in (rig.protocol, 3 - rig.protocol)
                      for b in dict.fromkeys((rig.baud, 1_000_000, 57_600, 115_200, 2_000_000, 3_000_000))]
            tried = [f"P{rig.protocol}@{rig.baud}"]
            for b, p in others[1:]:
                try:
                    fb, fp = probe(args.port, rig.ids[:1], [b], [p], timeout_s=0.03)
                except PortError:
                    tried.append(f"P{p}@{b}")
                    continue
                raise ConfigError(f"no servo answers at protocol {rig.protocol}, {rig.baud} baud on {args.port}, "
                                  f"but servo {rig.ids[0]} answers at protocol {fp}, {fb} baud: pass --protocol {fp} "
                                  f"--baud {fb} (or fix rig.toml)") from None
            raise ConfigError(f"no servo {rig.ids} answers on {args.port} (tried {', '.join(tried)}); check the 12 V "
                              "supply, the cable, and that the OpenCM runs the espin pass-through sketch") from None
    summary = execute(plan, rig, robot, args.port, segments=kinds, yes=args.yes, dry_run=args.dry_run,
                      log_path=log_path, plan_path=args.plan)
    if args.json:
        print_json(summary)
        return 0
    if args.dry_run:
        print(f"dry run: plan fits {rig.source} (protocol {rig.protocol}, IDs {rig.ids}, {rig.stream_rate_hz:g} Hz); "
              "nothing was sent")
        for s in summary["segments"]:
            print(f"  {s['kind']}: {s['setpoints']} setpoints over {s['duration_s']:.2f} s, ticks "
                  f"{s['ticks_min']}..{s['ticks_max']}, max bend rate {max(s['max_bend_rate_deg_s']):.1f} deg/s"
                  + (f", {s['operator_prompts']} operator prompts ({s['depth_mm'][0]:.0f} -> {s['depth_mm'][1]:.0f} mm)"
                     if s["operator_prompts"] else ""))
    else:
        total = summary["stream_cycles"] + summary["skipped_setpoints"]
        skipped = f" ({summary['skipped_setpoints']} skipped: the computer was busy)" if summary["skipped_setpoints"] else ""
        print(f"done: {summary['stream_cycles']} of {total} setpoints sent{skipped} in {summary['duration_s']:.2f} s, "
              f"{summary['deadline_misses']} deadline misses, p99 lateness {summary['late_ms_p99']:.2f} ms, "
              f"max tracking error {summary['max_tracking_error_ticks']} ticks; log {summary['log']}")
    for w in summary.get("warnings", []) if args.dry_run else []:
        print(f"  warning: {w}")
    return 0


# ---- emulator -----------------------------------------------------------------------------------
def run_emulator(args) -> int:
    from hw.emulator import run_emulator_cli

    try:
        return run_emulator_cli(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None


# ---- calibrate ----------------------------------------------------------------------------------
def _typed_pairs(sections) -> dict:
    from hw.calibrate import parse_pair_line

    out = {}
    for sec in sections:
        print(f"{sec}: command a few tick values (up, then back down, to measure backlash), measure the bend with a "
              "protractor and type 'TICKS BEND_DEG' per line; an empty line ends the section.", file=sys.stderr)
        ticks, bends = [], []
        while True:
            try:
                line = input(f"{sec}> ")
            except EOFError:
                break
            try:
                pair = parse_pair_line(line)
            except ValueError as e:
                print(f"  {e}; try again", file=sys.stderr)
                continue
            if pair is None:
                break
            ticks.append(pair[0])
            bends.append(math.radians(pair[1]))
        if ticks:
            out[sec] = (ticks, bends, None)
    return out


def run_calibrate(args) -> int:
    from hw.calibrate import calibrated_rig, fit_section, read_pairs_csv
    from hw.rig import load_rig, save_rig
    from planner.model.robot import load_robot

    rig = load_rig(args.rig)
    robot = load_robot(args.robot)
    pairs = read_pairs_csv(args.csv) if args.csv else _typed_pairs([s.section for s in rig.servos])
    if not pairs:
        raise ConfigError("no (ticks, bend) pairs given; nothing to calibrate")
    fits = {}
    for k, servo in enumerate(rig.servos):
        if servo.section not in pairs:
            continue
        ticks, bends, approach = pairs[servo.section]
        nominal = rig.tick_map(robot, k).ticks_per_rad / servo.gain
        fits[servo.section] = fit_section(servo.section, ticks, bends, nominal, approach)
    new = calibrated_rig(rig, robot, fits)
    header = "calibrated by 'espin calibrate' from " + (args.csv or "typed pairs") + \
        "".join(f"\n{f.section}: {f.n} pairs, rms {f.rms_deg:.2f} deg" for f in fits.values())
    out = save_rig(new, args.out, header)
    if args.json:
        print_json({"rig": str(out), "fits": {k: f.to_dict() for k, f in fits.items()}})
        return 0
    for f in fits.values():
        bl = f"{f.backlash_ticks:.1f} ticks" if f.backlash_measured else "not measured (approach from both sides)"
        if f.backlash_measured and f.backlash_fit_ticks < -0.5:
            bl += (f" (the fit gave {f.backlash_fit_ticks:.1f}: the bends measured coming from each side disagree with "
                   "a dead band; check the order of the rows or the approach column)")
        print(f"{f.section}: zero {f.zero_ticks} ticks, direction {f.direction:+d}, {f.ticks_per_rad:.1f} ticks/rad "
              f"(gain {f.gain:.3f}), backlash {bl}, rms {f.rms_deg:.2f} deg over {f.n} pairs")
    print(f"wrote {out}")
    return 0
