"""Start-up of the ``espin`` command against the bare import of what it needs, and a warm
``espin plan`` as a whole command before and after (:mod:`benchmarks.warm_plan`).

A user's first contact with espin is ``espin --help``, ``espin robot info`` and ``espin robot fk``:
they should cost little more than starting Python with CasADi and NumPy, the libraries the robot
model is written in. Each command and ``python -c "import casadi, numpy"`` run as fresh
processes, interleaved round by round (so load on the machine hits them alike), and the median
wall time of each is compared as a ratio. Goal: every ratio <= 1.5.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time

from benchmarks import warm_plan

BASELINE = ("bare import of casadi + numpy", [sys.executable, "-c", "import casadi, numpy"])
COMMANDS = {
    "espin --help": ["--help"],
    "espin robot info": ["robot", "info"],
    "espin robot fk": ["robot", "fk", "--theta1-deg", "20", "--theta2-deg", "-10"],
}
GOAL_RATIO = 1.5


def _once(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    return time.perf_counter() - t0


def run(quick: bool = False) -> dict:
    rounds = 5 if quick else 15
    runs = {"baseline": [], **{name: [] for name in COMMANDS}}
    argv = {name: [sys.executable, "-m", "planner.cli", *args] for name, args in COMMANDS.items()}
    _once(BASELINE[1])  # warm the file cache and the byte-code of every module once
    for a in argv.values():
        _once(a)
    for _ in range(rounds):
        runs["baseline"].append(_once(BASELINE[1]))
        for name, a in argv.items():
            runs[name].append(_once(a))
    base = statistics.median(runs["baseline"])
    commands = {}
    for name in COMMANDS:
        med = statistics.median(runs[name])
        commands[name] = {"median_s": round(med, 4), "p90_s": round(sorted(runs[name])[int(0.9 * (rounds - 1))], 4),
                          "ratio_to_bare_import": round(med / base, 3), "goal_met": med / base <= GOAL_RATIO}
    return {
        "what": "fresh-process wall time of each command vs python -c 'import casadi, numpy', interleaved, median",
        "rounds": rounds,
        "baseline": {"command": BASELINE[0], "median_s": round(base, 4)},
        "commands": commands,
        "goal_ratio": GOAL_RATIO,
        "all_goals_met": all(c["goal_met"] for c in commands.values()),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "warm_plan": warm_plan.run(quick),
    }
