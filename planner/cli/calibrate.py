"""``espin calibrate``: fit zero, gain and backlash per section from (ticks, measured bend) pairs
typed in at the bench or read from a CSV, and write a rig.toml."""

from __future__ import annotations

import math
import sys

from hw.calibrate import calibrated_rig, fit_section, parse_pair_line, read_pairs_csv
from hw.rig import load_rig, save_rig
from planner.cli.common import print_json
from planner.core.errors import ConfigError
from planner.model.robot import load_robot

EXAMPLE = ("espin calibrate --csv pairs.csv --out my-rig.toml\n"
           "  (CSV header: section,ticks,bend_deg[,approach]; without --csv the pairs are typed in)")


def add_arguments(p) -> None:
    p.add_argument("--rig", metavar="RIG_TOML", default=None, help="rig to start from (default: the shipped hw/data/rig.toml)")
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None, help="robot model (default: the shipped robot.toml)")
    p.add_argument("--csv", metavar="FILE", default=None, help="pairs from a CSV file instead of typing them")
    p.add_argument("--out", metavar="RIG_TOML", default="rig.toml", help="where to write the calibrated rig (default ./rig.toml)")
    p.add_argument("--json", action="store_true", help="print the fits as one JSON object")


def _typed_pairs(sections) -> dict:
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
            except ConfigError as e:
                print(f"  {e}; try again", file=sys.stderr)
                continue
            if pair is None:
                break
            ticks.append(pair[0])
            bends.append(math.radians(pair[1]))
        if ticks:
            out[sec] = (ticks, bends, None)
    return out


def run(args) -> int:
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
