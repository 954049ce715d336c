"""The live progress line of ``espin execute`` on the operator's terminal.

One line, rewritten in place about ten times a second::

    insertion 1/1  mark 26.0 mm  43%  1:12 left  tracking 2 ticks  late 0

(the phase, what the tube's mark reads, how much of the plan's motion is done, the plan time
left, the largest tracking error of the last read-back, the cycles that started late). Only on a
terminal: with ``--no-progress``, or when stderr is a file or a pipe, nothing is written, so logs
and scripts see only the final summary line. Prompts clear the line first.
"""

from __future__ import annotations

import shutil
import sys
import time

REFRESH_S = 0.1


def _clock(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 60}:{s % 60:02d}"


class Progress:
    """``stream`` (default stderr); ``enabled`` None = only on a terminal. :meth:`start` gives the
    total plan time of the run; :meth:`phase_done` counts the finished phases' time."""

    def __init__(self, stream=None, enabled: bool | None = None):
        self.stream = stream or sys.stderr
        self.enabled = bool(self.stream.isatty()) if enabled is None else enabled
        self.total_s = 0.0
        self.done_s = 0.0
        self._last = 0.0
        self._shown = False

    def start(self, total_s: float) -> None:
        self.total_s = max(total_s, 1e-9)

    def phase_done(self, duration_s: float) -> None:
        self.done_s += duration_s

    def line(self, st, sp, s: float, rb) -> str:
        """The text for phase ``sp`` at plan time ``s``, after read-back ``rb``; ``st`` the RunState."""
        done = self.done_s + s
        pct = 100.0 * min(1.0, done / self.total_s)
        parts = [f"{sp.kind} {sp.part[0]}/{sp.part[1]}" + (" jet on" if sp.jet else "")]
        if sp.kind != "sweep" or sp.stage is not None:
            pushed = sp.at(s).depth_mm - sp.home_depth_mm
            parts.append(f"mark {pushed:.1f} mm")
        err = max(rb.err_ticks[:sp.theta_rad.shape[1]]) if rb.err_ticks else None  # the sections' axes
        parts += [f"{pct:3.0f}%", f"{_clock(self.total_s - done)} left",
                  "tracking " + ("-" if err is None else f"{err} ticks"), f"late {st.late}"]
        return "  ".join(parts)

    def update(self, st, sp, s: float, rb, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < REFRESH_S:
            return
        self._last = now
        width = shutil.get_terminal_size((100, 20)).columns - 1
        self.stream.write("\r" + self.line(st, sp, s, rb)[:width].ljust(width))
        self.stream.flush()
        self._shown = True

    def clear(self) -> None:
        """Remove the line (before a prompt, a warning or the summary)."""
        if self.enabled and self._shown:
            width = shutil.get_terminal_size((100, 20)).columns - 1
            self.stream.write("\r" + " " * width + "\r")
            self.stream.flush()
            self._shown = False
