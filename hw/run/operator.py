"""What the executor asks the person at the rig, in the bench's language.

The tube carries a scale whose 0 is home (the needle at the entry, where the insertion starts),
so every depth is said as what the mark reads: "push the tube in until the mark reads 26 mm
(step 3 of 20)", never a depth below the entry plane. The high voltage is asked for by name:
"switch the high voltage ON". The rig has no tilt actuator: a plan whose rigid tube is tilted about
the entry point is preceded by "tilt the tube 4.2° about the entry point, its inner end towards
the patient's right (phantom direction ...)" (planner.model.tube_tilt.tilt_instruction). Any
answer q/quit/stop/n/no stops the run (a safe stop).
"""

from __future__ import annotations

import sys

from hw.errors import StopRun
from hw.rig.stage import mm_text

STOP_WORDS = ("q", "quit", "stop", "n", "no")
ENTER = ", then press Enter (q + Enter stops): "


def mark_text(pushed_mm: float) -> str:
    """What the tube's mark reads at ``pushed_mm`` ahead of home (never a negative number)."""
    if pushed_mm >= -0.05:
        return f"{mm_text(pushed_mm)} mm"
    return f"{mm_text(-pushed_mm)} mm behind its 0 line"


class Operator:
    """Asks through ``ask(text) -> answer`` (default ``input``), after clearing the ``progress``
    line; writes a ``prompt`` record for every question to ``log`` (with ``now()`` s)."""

    def __init__(self, ask, progress, log, now):
        self.ask = ask or input
        self.progress, self.log, self.now = progress, log, now

    def _ask(self, text: str, record: dict, stop_reason: str) -> None:
        self.progress.clear()
        self.log.write({"event": "prompt", "t_s": self.now(), **record, "text": text})
        answer = self.ask(text)
        if str(answer).strip().lower() in STOP_WORDS:
            raise StopRun(f"stopped by the operator {stop_reason}", "operator")

    def move_tube(self, pushed_mm: float, previous_mm: float | None, step: int, of: int, retract: bool) -> None:
        """Ask for the tube at ``pushed_mm`` (step ``step`` of ``of``)."""
        verb = "pull the tube back" if retract or (previous_mm is not None and pushed_mm < previous_mm - 1e-9) \
            else "push the tube in"
        what = "retraction" if retract else "insertion"
        self._ask(f"{verb} until the mark reads {mark_text(pushed_mm)} (step {step} of {of})" + ENTER,
                  {"step": step, "of": of, "pushed_mm": round(pushed_mm, 3), "what": what},
                  f"at {what} step {step}/{of} ({mark_text(pushed_mm)})")

    def tilt_tube(self, instruction: str, angle_deg: float) -> None:
        """Ask for the tube's tilt about the entry point before anything is pushed (``instruction``:
        the plan's words for it)."""
        self._ask(f"{instruction}, and lock it there before the push" + ENTER,
                  {"what": "tube_tilt", "tilt_deg": round(angle_deg, 3)}, "before setting the tube's tilt")

    def home(self) -> None:
        """Ask for the tube at its home mark before the stage takes it as home."""
        self._ask("set the tube at its home mark (the mark reads 0 mm: the needle at the entry)" + ENTER,
                  {"what": "home"}, "before homing the stage")

    def high_voltage(self, on: bool, where: str) -> None:
        """Ask for the high voltage ON or OFF (``where``: the phase that begins)."""
        state = "ON" if on else "OFF"
        why = f"the jet phase begins: {where}" if on else f"the jet phase is over; next: {where}"
        self._ask(f"switch the high voltage {state} ({why})" + ENTER, {"what": f"hv_{state.lower()}"},
                  f"at 'switch the high voltage {state}' ({where})")

    def announce(self, text: str) -> None:
        """Tell the operator something that needs no answer (unattended runs)."""
        self.progress.clear()
        print(f"espin execute: {text}", file=sys.stderr, flush=True)
