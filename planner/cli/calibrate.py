"""``espin calibrate``: fit zero, gain and backlash per section from (ticks, measured bend) pairs
typed in at the bench or read from a CSV, and write a rig.toml. With ``--step`` espin moves the
servos itself: each section through a list of ticks (and the insertion stage through its travel),
waiting at every step for the measured bend (or the tube's mark reading), typed or from a camera's
CSV, then fits the map, the backlash and the stage's mm per revolution."""

from __future__ import annotations

import math
import sys

from hw.bus.bus import Bus
from hw.calibration.calibrate import calibrated_rig, fit_section, parse_pair_line, read_pairs_csv
from hw.calibration.calibrate_step import (
    CameraCsv,
    calibrated_stage,
    fit_stage,
    run_steps,
    section_steps,
    stage_steps,
)
from hw.emulator.emulator import Emulator
from hw.rig.rig import load_rig, save_rig
from planner.cli.common import finite_float, print_json
from planner.core.errors import ConfigError
from planner.model.robot import load_robot

EXAMPLE = ("espin calibrate --csv pairs.csv --out my-rig.toml\n"
           "  (CSV header: section,ticks,bend_deg[,approach]; without --csv the pairs are typed in)\n"
           "  espin calibrate --step --port /dev/ttyACM0 --out my-rig.toml            # espin moves, you measure\n"
           "  espin calibrate --step --port /dev/ttyACM0 --axes stage --camera-csv cam.csv")


def add_arguments(p) -> None:
    p.add_argument("--rig", metavar="RIG_TOML", default=None, help="rig to start from (default: the shipped hw/data/rig.toml)")
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None, help="robot model (default: the shipped robot.toml)")
    p.add_argument("--csv", metavar="FILE", default=None, help="pairs from a CSV file instead of typing them")
    p.add_argument("--out", metavar="RIG_TOML", default="rig.toml", help="where to write the calibrated rig (default ./rig.toml)")
    p.add_argument("--json", action="store_true", help="print the fits as one JSON object")
    g = p.add_argument_group("--step: espin moves the servos")
    g.add_argument("--step", action="store_true", help="step the axes through their ticks and ask for each measurement")
    g.add_argument("--port", metavar="DEV|sim", default=None, help="serial device of the OpenCM (needed with --step)")
    g.add_argument("--axes", default=None,
                   help="which axes to step, comma-separated (default: every section's servo and stage if rig.toml has one)")
    g.add_argument("--range-deg", type=finite_float, default=25.0, help="largest bend stepped to, deg (default 25)")
    g.add_argument("--step-deg", type=finite_float, default=5.0, help="bend between steps, deg (default 5)")
    g.add_argument("--travel-mm", type=finite_float, default=40.0, help="how far the stage is stepped out, mm (default 40)")
    g.add_argument("--step-mm", type=finite_float, default=10.0, help="stage advance between steps, mm (default 10)")
    g.add_argument("--camera-csv", metavar="FILE", default=None,
                   help="read each measurement from rows 'axis,step,value' a camera tool appends to FILE "
                        "(degrees for a section, mm for the stage) instead of typing it")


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


def _typed_measurement(axis: str, step: int, of: int, ticks: int) -> float:
    """Ask the operator for one reading until it is a number."""
    what = "the tube's mark reads, mm" if axis == "stage" else "the bend, degrees (protractor)"
    while True:
        text = input(f"{axis} at {ticks} ticks (step {step} of {of}): {what}? ")
        try:
            return float(text.replace(",", "."))
        except ValueError:
            print(f"  expected a number, got {text.strip()!r}; try again", file=sys.stderr)


def _step_plans(args, rig, robot) -> dict:
    sections = [s.section for s in rig.servos]  # section1, section2 (, section3)
    axes = [a.strip() for a in (args.axes or ",".join(sections + (["stage"] if rig.stage else []))).split(",")]
    plans = {}
    for a in axes:
        if a == "stage":
            if rig.stage is None:
                raise ConfigError("--axes stage: the rig has no [stage]; add one to rig.toml first")
            plans[a] = stage_steps(rig.stage.home_ticks, rig.stage.mm_per_tick, args.travel_mm, args.step_mm)
        elif a in sections:
            k = sections.index(a)
            plans[a] = section_steps(rig.servos[k].zero_ticks, rig.tick_map(robot, k).ticks_per_rad, args.range_deg,
                                     args.step_deg)
        else:
            raise ConfigError(f"--axes {a!r}: choose from {', '.join(sections)}, stage")
    return plans


def _stepped(args, rig, robot) -> dict:
    """Run the stepping (on --port, or an in-process emulator for 'sim'): {axis: (ticks, values)}."""
    if not args.port:
        raise ConfigError("--step moves the servos: give --port DEV (or sim for the emulator)")
    plans = _step_plans(args, rig, robot)
    measure = CameraCsv(args.camera_csv) if args.camera_csv else _typed_measurement
    home = None if args.camera_csv else (lambda: input("set the tube at its home mark (it reads 0 mm), then press Enter: "))
    emu = None
    port = args.port
    if port == "sim":
        emu = Emulator(rig.protocol, rig.ids + ([rig.stage.id] if rig.stage else []), rig.baud).start()
        port = emu.port
    try:
        with Bus(port, rig.baud, rig.protocol, timeout_s=max(rig.timeout_s, 0.05), retries=1) as bus:
            return run_steps(bus, rig, robot, plans, measure, before_home=home)
    finally:
        if emu is not None:
            emu.stop()


def _fits(args, rig, robot):
    """(section fits, stage fit or None, where the data came from)."""
    stage_fit = None
    if args.step:
        got = _stepped(args, rig, robot)
        pairs = {a: (t, [math.radians(v) for v in vals], None) for a, (t, vals) in got.items() if a != "stage"}
        if "stage" in got:
            stage_fit = fit_stage(*got["stage"], rig.stage.mm_per_rev)
        source = "espin calibrate --step" + (f" with {args.camera_csv}" if args.camera_csv else " (typed readings)")
    else:
        pairs = read_pairs_csv(args.csv) if args.csv else _typed_pairs([s.section for s in rig.servos])
        source = "espin calibrate from " + (args.csv or "typed pairs")
    if not pairs and stage_fit is None:
        raise ConfigError("no (ticks, bend) pairs given; nothing to calibrate")
    fits = {}
    for k, servo in enumerate(rig.servos):
        if servo.section in pairs:
            ticks, bends, approach = pairs[servo.section]
            nominal = rig.tick_map(robot, k).ticks_per_rad / servo.gain
            fits[servo.section] = fit_section(servo.section, ticks, bends, nominal, approach)
    return fits, stage_fit, source


def run(args) -> int:
    rig = load_rig(args.rig)
    robot = load_robot(args.robot)
    fits, stage_fit, source = _fits(args, rig, robot)
    new = calibrated_rig(rig, robot, fits)
    if stage_fit is not None:
        new = calibrated_stage(new, stage_fit)
    header = f"calibrated by '{source}'" + "".join(f"\n{f.section}: {f.n} pairs, rms {f.rms_deg:.2f} deg" for f in fits.values()) \
        + (f"\nstage: {stage_fit.n} readings, rms {stage_fit.rms_mm:.3f} mm" if stage_fit else "")
    out = save_rig(new, args.out, header)
    if args.json:
        print_json({"rig": str(out), "fits": {k: f.to_dict() for k, f in fits.items()},
                    "stage": None if stage_fit is None else stage_fit.to_dict()})
        return 0
    for f in fits.values():
        bl = f"{f.backlash_ticks:.1f} ticks" if f.backlash_measured else "not measured (approach from both sides)"
        if f.backlash_measured and f.backlash_fit_ticks < -0.5:
            bl += (f" (the fit gave {f.backlash_fit_ticks:.1f}: the bends measured coming from each side disagree with "
                   "a dead band; check the order of the rows or the approach column)")
        print(f"{f.section}: zero {f.zero_ticks} ticks, direction {f.direction:+d}, {f.ticks_per_rad:.1f} ticks/rad "
              f"(gain {f.gain:.3f}), backlash {bl}, rms {f.rms_deg:.2f} deg over {f.n} pairs")
    if stage_fit is not None:
        print(f"stage: {stage_fit.mm_per_rev:.3f} mm per revolution ({stage_fit.mm_per_rev / robot.ticks_per_rev * 1000:.2f} um per tick), "
              f"direction {stage_fit.direction:+d}, backlash {stage_fit.backlash_mm:.3f} mm, rms {stage_fit.rms_mm:.3f} mm "
              f"over {stage_fit.n} readings")
    print(f"wrote {out}")
    return 0
