"""What the executor concludes from each read-back: the servos' answers, the faults they show, and
whether the run must stop.

Every cycle reads the present position of every axis (:mod:`hw.rig.axes`: the sections, and the
insertion stage with its load) with one BULK_READ (P1) / SYNC_READ (P2). :class:`FaultMonitor`
keeps the counts across cycles and decides, in this order:

- a servo reporting an error bit (overload, overheating, a P2 hardware alert) stops the run; a
  Protocol 2.0 alert bit says only that something is wrong, so once the safe stop is out the
  servo's Hardware Error Status is read (:meth:`FaultMonitor.name_alert`, with a deadline that a
  busy computer cannot miss) and the stop names the fault (overheating, overload, ...);
- ``max_consecutive_timeouts`` read-backs in a row without an answer stop it, and so do
  ``max_consecutive_checksum_errors`` corrupted ones; a single miss does not;
- the tracking error (|present - reference| beyond what the servo could cover at its speed cap)
  above the axis's tolerance for two cycles in a row stops it: a jammed tendon, or a stage whose
  tube stopped following its goal (stalled, obstructed), stays off; one late answer does not;
- the stage's load above its limit for two cycles in a row stops it (pushing against something).

After a miss the first answer may be a late answer to the earlier request, so it is logged but
not trusted (``stale``); the second good answer in a row clears the miss counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hw.bus import dynamixel as dx
from hw.bus.bus import Bus
from hw.errors import BusChecksumError, BusTimeout, PortVanished, StopRun
from hw.rig.axes import Axis, decode, read_items
from hw.rig.rig import Rig

HARDWARE_STATUS_TIMEOUT_S = 0.1
"""Deadline of each read of a Protocol 2.0 servo's Hardware Error Status after its alert, s. It is
read after the safe stop, when nothing waits on it: ten times the rig's read-back timeout, so a
busy computer or a slow answer still gets the fault its name."""
HARDWARE_STATUS_TRIES = 4
"""Reads of the Hardware Error Status before the stop says only "hardware alert"."""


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
    """Present position of each axis, ticks, in axis order (None: no usable answer)."""
    faults: list[dict] = field(default_factory=list)
    """What went wrong: ``{"id", "faults"}`` per servo reporting error bits, ``{"fault":
    "timeout"|"checksum", "message"}`` for the bus, ``{"fault": "tracking", "err_ticks"}``."""
    stale: bool = False
    """The first answer after a miss: perhaps a late answer to the earlier request, not trusted."""
    err_ticks: list[int] | None = None
    """Tracking error of each axis, ticks (None when not measured this cycle)."""
    loads: list[float | None] | None = None
    """Present load of each axis, % of the maximum torque (None where it was not read)."""

    @property
    def fresh(self) -> bool:
        """An answer whose positions can be trusted."""
        return self.present is not None and not self.stale


class FaultMonitor:
    """The read-back of every cycle of one run, its fault counts, and the decision to stop."""

    def __init__(self, rig: Rig, axes: list[Axis]):
        self.rig = rig
        self.axes = axes
        self.timeouts = 0
        """Read-backs without an answer in time, in all."""
        self.checksum_errors = 0
        """Corrupted read-backs, in all."""
        self.max_err = 0
        """Largest tracking error seen, ticks."""
        self.timeouts_in_row = 0
        self.checksum_in_row = 0
        self.tracking_in_row = 0
        self.load_in_row = 0
        self.max_load = 0.0
        """Largest |stage load| seen, %."""
        self.probation = False
        """An answer came after a miss; one more good answer and the bus is trusted again."""

    # ---- read back -------------------------------------------------------------------------------
    def read_back(self, bus: Bus, prefix: bytes = b"") -> ReadBack:
        """Read every axis once (no retry: the next cycle is the retry), after the packets
        ``prefix`` (the cycle's goals) in the same write."""
        rig = self.rig
        try:
            pkts = bus.read_items(read_items(self.axes, bus.protocol), timeout_s=rig.timeout_s, retries=0, prefix=prefix)
        except BusTimeout as e:
            self.timeouts += 1
            self.timeouts_in_row += 1
            self.probation = False
            return ReadBack(present=None, faults=[{"fault": "timeout", "message": str(e)}])
        except BusChecksumError as e:
            self.checksum_errors += 1
            self.checksum_in_row += 1
            self.probation = False
            return ReadBack(present=None, faults=[{"fault": "checksum", "message": str(e)}])
        present, loads = decode(self.axes, bus.protocol, pkts)
        faults = [{"id": p.id, "faults": fl} for p in pkts if (fl := p.faults())]
        return ReadBack(present, faults, stale=self._after_miss(), loads=loads)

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
        """Mark the faults of a fresh answer: a 'load' fault for an axis pushing harder than its
        limit, and (when ``tracking_ref`` = (ticks, allowance) per axis is given) the tracking
        error max(0, |present - ticks| - allowance), a 'tracking' fault above the tolerance."""
        if not rb.fresh:
            return
        for ax, load in zip(self.axes, rb.loads or [], strict=False):
            if ax.load_limit_percent is not None and load is not None:
                self.max_load = max(self.max_load, abs(load))
                if abs(load) > ax.load_limit_percent:
                    rb.faults.append({"fault": "load", "id": ax.id, "load_percent": round(abs(load), 1)})
        if tracking_ref is None:
            return
        ref, allowance = tracking_ref
        # |present - where a servo moving at its speed cap towards the goals would be|, less a
        # cycle's allowance
        rb.err_ticks = [max(0, abs(int(a) - int(b)) - int(c)) for a, b, c in zip(rb.present, ref, allowance, strict=False)]
        over = [e > ax.tolerance_ticks for e, ax in zip(rb.err_ticks, self.axes, strict=False)]
        if any(over):
            rb.faults.append({"fault": "tracking", "err_ticks": max(rb.err_ticks)})

    # ---- decide ----------------------------------------------------------------------------------
    def decide(self, rb: ReadBack, last_sent) -> None:
        """StopRun when this read-back ends the run; ``last_sent`` = the ticks sent last."""
        self._stop_on_servo_error(rb.faults)
        self._stop_on_bus_errors(rb.faults)
        if rb.fresh:
            self._stop_on_load(rb)
        if rb.err_ticks is not None:
            self._stop_on_tracking(rb, last_sent)

    def _stop_on_load(self, rb: ReadBack) -> None:
        """Two read-backs in a row with an axis's |load| above its limit: stalled or obstructed."""
        over = [f for f in rb.faults if f.get("fault") == "load"]
        self.load_in_row = self.load_in_row + 1 if over else 0
        if self.load_in_row >= 2:
            f = over[0]
            ax = next(a for a in self.axes if a.id == f["id"])
            raise StopRun(f"the insertion stage (id {ax.id}) pushes with {f['load_percent']:.0f} % of its torque, above "
                          f"its {ax.load_limit_percent:.0f} % limit: the tube is stalled or obstructed", "stage_load", ax.id)

    def servo_fault(self, servo_id: int, names: list[str], note: str = "") -> StopRun:
        """The stop for servo ``servo_id`` reporting the faults ``names`` (the first is the log's fault)."""
        sec = next(a.name for a in self.axes if a.id == servo_id)
        return StopRun(f"servo {servo_id} ({sec}) reports {', '.join(names)}{note}", names[0], servo_id)

    def _stop_on_servo_error(self, faults: list[dict]) -> None:
        # a P2 alert stops at once; its name is read after the safe stop (name_alert)
        for f in faults:
            if "faults" in f:
                raise self.servo_fault(f["id"], f["faults"])

    def name_alert(self, bus: Bus, stop: StopRun) -> StopRun:
        """``stop`` named by the servo's Hardware Error Status when it is a Protocol 2.0 hardware
        alert (read after the safe stop: the alert bit says only that something is wrong), else
        ``stop`` itself. Late answers to earlier requests are dropped first, and an answer that is
        not the one-byte status (a late read-back) is read again."""
        if stop.fault != "hardware_alert" or bus.protocol != 2 or stop.servo is None:
            return stop
        for _ in range(HARDWARE_STATUS_TRIES):
            bus.discard_input()
            try:
                value = bus.read_field(stop.servo, "hardware_error", timeout_s=HARDWARE_STATUS_TIMEOUT_S, retries=0)
            except (BusTimeout, BusChecksumError):
                continue
            except PortVanished:
                break
            names = dx.hardware_error_faults(value)
            return self.servo_fault(stop.servo, names) if names else stop
        return self.servo_fault(stop.servo, ["hardware_alert"], " (its Hardware Error Status could not be read)")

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
        bends = [e for e, a in zip(rb.err_ticks, self.axes, strict=False) if not a.is_stage]
        self.max_err = max(self.max_err, max(bends))
        # each axis against its own tolerance; the worst in its tolerance's units
        ratio = [e / a.tolerance_ticks for e, a in zip(rb.err_ticks, self.axes, strict=False)]
        j = int(np.argmax(ratio))
        # two cycles in a row: a jammed tendon stays off, a single late answer does not
        self.tracking_in_row = self.tracking_in_row + 1 if ratio[j] > 1 else 0
        if self.tracking_in_row < 2:
            return
        a, worst = self.axes[j], rb.err_ticks[j]
        if a.is_stage:
            st = self.rig.stage
            raise StopRun(f"the insertion stage (id {a.id}) does not follow its goal: the tube is "
                          f"{worst * st.mm_per_tick:.1f} mm off it (tolerance {st.tracking_tolerance_mm:g} mm; commanded "
                          f"{last_sent[j]}, present {rb.present[j]} ticks): stalled, obstructed or too slow", "stage", a.id)
        raise StopRun(f"tracking error of {a.name} (id {a.id}) is {worst} ticks > tolerance "
                      f"{a.tolerance_ticks} (commanded {last_sent[j]}, present {rb.present[j]}); "
                      "the tendon may be jammed or the load too high", "tracking", a.id)
