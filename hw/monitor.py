"""What the executor concludes from each read-back: the servos' answers, the faults they show, and
whether the run must stop.

Every cycle reads the present position of every servo with one BULK_READ (P1) / SYNC_READ (P2).
:class:`FaultMonitor` keeps the counts across cycles and decides, in this order:

- a servo reporting an error bit (overload, overheating, a P2 hardware alert) stops the run;
- ``max_consecutive_timeouts`` read-backs in a row without an answer stop it, and so do
  ``max_consecutive_checksum_errors`` corrupted ones; a single miss does not;
- the tracking error (|present - reference| beyond what the servo could cover at its speed cap)
  above ``tracking_tolerance_ticks`` for two cycles in a row stops it: a jammed tendon stays off,
  one late answer does not.

After a miss the first answer may be a late answer to the earlier request, so it is logged but
not trusted (``stale``); the second good answer in a row clears the miss counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hw import dynamixel as dx
from hw import mx28
from hw.bus import Bus
from hw.errors import BusChecksumError, BusTimeout, StopRun
from hw.rig import Rig


class TrackingReference:
    """Where a servo moving at its speed cap towards each sent goal in turn would be: the
    reference of the tracking error (after a skipped stretch the goal jumps and the servo needs
    time to get there)."""

    def __init__(self, start_ticks: np.ndarray, cap_ticks_s: np.ndarray, t: float):
        self.expect = start_ticks.astype(float)
        self.prev_sent = start_ticks
        self.cap = cap_ticks_s
        """(servos,) speed cap of each servo, ticks/s."""
        self.t_prev = t

    def step(self, t: float, sent: np.ndarray) -> np.ndarray:
        """The reference at ``t`` (monotonic s) per servo, ticks; ``sent`` is then the newest goal."""
        reach = self.cap * (t - self.t_prev)
        self.expect = self.expect + np.clip(self.prev_sent - self.expect, -reach, reach)
        self.prev_sent, self.t_prev = sent, t
        return np.rint(self.expect).astype(int)


@dataclass
class ReadBack:
    """One cycle's read-back."""

    present: list[int] | None
    """Present position of each servo, ticks, in rig order (None: no usable answer)."""
    faults: list[dict] = field(default_factory=list)
    """What went wrong: ``{"id", "faults"}`` per servo reporting error bits, ``{"fault":
    "timeout"|"checksum", "message"}`` for the bus, ``{"fault": "tracking", "err_ticks"}``."""
    stale: bool = False
    """The first answer after a miss: perhaps a late answer to the earlier request, not trusted."""
    err_ticks: list[int] | None = None
    """Tracking error of each servo, ticks (None when not measured this cycle)."""

    @property
    def fresh(self) -> bool:
        """An answer whose positions can be trusted."""
        return self.present is not None and not self.stale


class FaultMonitor:
    """The read-back of every cycle of one run, its fault counts, and the decision to stop."""

    def __init__(self, rig: Rig):
        self.rig = rig
        self.timeouts = 0
        """Read-backs without an answer in time, in all."""
        self.checksum_errors = 0
        """Corrupted read-backs, in all."""
        self.max_err = 0
        """Largest tracking error seen, ticks."""
        self.timeouts_in_row = 0
        self.checksum_in_row = 0
        self.tracking_in_row = 0
        self.probation = False
        """An answer came after a miss; one more good answer and the bus is trusted again."""

    # ---- read back -------------------------------------------------------------------------------
    def read_back(self, bus: Bus, position: mx28.Field) -> ReadBack:
        """Read ``position`` of every servo once (no retry: the next cycle is the retry)."""
        rig = self.rig
        try:
            pkts = bus.read_many(position.address, position.size, rig.ids, timeout_s=rig.timeout_s, retries=0)
        except BusTimeout as e:
            self.timeouts += 1
            self.timeouts_in_row += 1
            self.probation = False
            return ReadBack(None, [{"fault": "timeout", "message": str(e)}])
        except BusChecksumError as e:
            self.checksum_errors += 1
            self.checksum_in_row += 1
            self.probation = False
            return ReadBack(None, [{"fault": "checksum", "message": str(e)}])
        present = [dx.from_le(p.params, signed=position.signed) for p in pkts]
        faults = [{"id": p.id, "faults": fl} for p in pkts if (fl := p.faults())]
        return ReadBack(present, faults, stale=self._after_miss())

    def _after_miss(self) -> bool:
        """True when this answer follows a miss and cannot be trusted yet."""
        if not (self.timeouts_in_row or self.checksum_in_row):
            return False
        if self.probation:  # the second good answer in a row: the bus is trusted again
            self.timeouts_in_row = self.checksum_in_row = 0
            self.probation = False
            return False
        # the first answer after a miss may be a late answer to the earlier request (a servo
        # answering too slowly): do not trust its position, do not reset the miss count
        self.probation = True
        return True

    # ---- classify --------------------------------------------------------------------------------
    def classify(self, rb: ReadBack, tracking_ref=None) -> None:
        """Measure the tracking error of a fresh answer when ``tracking_ref`` = (ticks, allowance)
        per servo is given: max(0, |present - ticks| - allowance); a 'tracking' fault above the
        tolerance."""
        if tracking_ref is None or not rb.fresh:
            return
        ref, allowance = tracking_ref
        # |present - the command the servo has had a cycle for|, less what the servo could not
        # yet cover at its speed cap (after a skipped stretch the step is larger)
        rb.err_ticks = [max(0, abs(int(a) - int(b)) - int(c)) for a, b, c in zip(rb.present, ref, allowance, strict=False)]
        if max(rb.err_ticks) > self.rig.tracking_tolerance_ticks:
            rb.faults.append({"fault": "tracking", "err_ticks": max(rb.err_ticks)})

    # ---- decide ----------------------------------------------------------------------------------
    def decide(self, bus: Bus, rb: ReadBack, last_sent) -> None:
        """StopRun when this read-back ends the run; ``last_sent`` = the ticks sent last."""
        self._stop_on_servo_error(bus, rb.faults)
        self._stop_on_bus_errors(rb.faults)
        if rb.err_ticks is not None:
            self._stop_on_tracking(rb, last_sent)

    def _stop_on_servo_error(self, bus: Bus, faults: list[dict]) -> None:
        for f in faults:
            if "id" not in f:
                continue
            names = f["faults"]
            if "hardware_alert" in names and bus.protocol == 2:
                try:  # the alert bit says only that something is wrong; the status says what
                    hw_error = bus.read_field(f["id"], "hardware_error", timeout_s=self.rig.timeout_s, retries=2)
                    names = dx.hardware_error_faults(hw_error) or names
                except (BusTimeout, BusChecksumError):
                    pass
            sec = next(s.section for s in self.rig.servos if s.id == f["id"])
            raise StopRun(f"servo {f['id']} ({sec}) reports {', '.join(names)}", names[0], f["id"])

    def _stop_on_bus_errors(self, faults: list[dict]) -> None:
        rig = self.rig
        timed_out = any(f.get("fault") == "timeout" for f in faults)
        corrupted = any(f.get("fault") == "checksum" for f in faults)
        if timed_out and self.timeouts_in_row >= rig.max_consecutive_timeouts:
            raise StopRun(f"{self.timeouts_in_row} read-backs without an answer in time ({faults[-1]['message']}); "
                          "a servo is unpowered, disconnected or answering too slowly", "timeout")
        if corrupted and self.checksum_in_row >= rig.max_consecutive_checksum_errors:
            raise StopRun(f"{self.checksum_in_row} corrupted read-backs in a row; check the bus cable, connectors "
                          "and termination", "checksum")

    def _stop_on_tracking(self, rb: ReadBack, last_sent) -> None:
        rig = self.rig
        worst = max(rb.err_ticks)
        self.max_err = max(self.max_err, worst)
        # two cycles in a row: a jammed tendon stays off, a single late answer does not
        self.tracking_in_row = self.tracking_in_row + 1 if worst > rig.tracking_tolerance_ticks else 0
        if self.tracking_in_row >= 2:
            j = int(np.argmax(rb.err_ticks))
            s = rig.servos[j]
            raise StopRun(f"tracking error of {s.section} (id {s.id}) is {worst} ticks > tolerance "
                          f"{rig.tracking_tolerance_ticks} (commanded {last_sent[j]}, present {rb.present[j]}); "
                          "the tendon may be jammed or the load too high", "tracking", s.id)
