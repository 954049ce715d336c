"""Our pyserial driver against our MX-28 emulator, over real pseudo-terminals, both protocols.

No test here retries silently: buses are opened with ``retries=0`` (except where retrying is what
is tested) and a 0.5 s timeout, so an answer that does not come is a failure, and a pause of the
shared machine shorter than half a second is not. Where time matters, the emulator's own clock is
used (its motion), or the wait is for the emulator to have done the thing (its output counter).
"""

from __future__ import annotations

import errno
import os
import time
import warnings

import pytest
import serial

import hw.bus.bus as busmod
from hw.bus import dynamixel as dx
from hw.bus import servo_facts
from hw.bus.bus import Bus, FtdiLatencyWarning, ftdi_latency_ms, open_error, probe
from hw.emulator.emulator import Emulator
from hw.errors import BusChecksumError, BusTimeout, PortError, PortVanished
from planner.core.errors import ConfigError, HardwareError

PATIENT_S = 0.5
"""Read timeout of these tests, s: far beyond an answer's ~0.1 ms, far beyond a busy pause."""


class ManualClock:
    """The emulated servos' clock, moved by the test: their motion depends on it alone."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture(params=[1, 2], ids=["P1", "P2"])
def emu(request):
    with Emulator(request.param, ids=(1, 2), return_delay_us=0) as e:
        yield e


def _bus(emu, **kw) -> Bus:
    return Bus(emu.port, 1_000_000, emu.protocol, timeout_s=kw.pop("timeout_s", PATIENT_S), retries=kw.pop("retries", 0), **kw)


def _wait_for_output(emu, bytes_before: int, limit_s: float = 5.0) -> None:
    """Return once the emulator has written more than ``bytes_before`` bytes to the pty."""
    t_end = time.monotonic() + limit_s
    while emu.bytes_out <= bytes_before:
        assert time.monotonic() < t_end, "the emulator never wrote its (late) answer"
        time.sleep(0.001)


def test_ping_reports_the_mx28_model(emu):
    with _bus(emu) as bus:
        assert bus.ping(1) == bus.ping(2) == servo_facts.SERVO.facts(emu.protocol).model_number
        with pytest.raises(BusTimeout, match="no answer"):
            bus.ping(7, retries=0, timeout_s=0.05)  # silence: no pause can fake an answer


def test_read_write_round_trip_and_sync_write(emu):
    with _bus(emu) as bus:
        assert bus.read_field(1, "max_position") == 4095 and bus.read_field(2, "return_delay") == 0
        bus.write_field(1, "led", 1)
        assert bus.read_field(1, "led") == 1 and bus.read_field(2, "led") == 0
        for i in (1, 2):
            bus.write_field(i, "torque_enable", 1)
        g = bus.table["goal_position"]
        n = bus.sync_write(g.address, g.size, {1: 2100, 2: 1990})
        assert n == len(dx.encode_instruction(emu.protocol, 0xFE, dx.SYNC_WRITE,
                                              dx.sync_write_params(emu.protocol, g.address, g.size, {1: 0, 2: 0})))
        assert bus.read_field(1, "goal_position") == 2100 and bus.read_field(2, "goal_position") == 1990


def test_bulk_or_sync_read_returns_positions_in_id_order(emu):
    with _bus(emu) as bus:
        emu.servos[1].position, emu.servos[2].position = 1000.0, 3000.0
        p = bus.table["present_position"]
        pk = bus.read_many(p.address, p.size, [2, 1])
        assert [(x.id, dx.from_le(x.params)) for x in pk] == [(2, 3000), (1, 1000)]


@pytest.mark.parametrize("protocol", [1, 2])
def test_motion_is_limited_by_the_moving_speed(protocol):
    """On the emulator's own clock: 50 ms after the goal, the servo is exactly speed x 50 ms on."""
    clock = ManualClock()
    with Emulator(protocol, ids=(1, 2), return_delay_us=0, clock=clock) as emu, _bus(emu) as bus:
        bus.write_field(1, "speed", 50)  # P1: 5.7 rpm, P2: 11.45 rpm
        bus.write_field(1, "torque_enable", 1)
        bus.write_field(1, "goal_position", 2600)
        assert bus.read_field(1, "present_position") == 2048  # no time has passed for the servo
        clock.t += 0.05
        speed = servo_facts.speed_ticks_per_s(protocol, 50)
        assert bus.read_field(1, "present_position") == round(2048 + speed * 0.05)
        assert bus.read_field(1, "moving") == 1
        clock.t += 10.0  # long enough for the 552 ticks at either speed
        assert bus.read_field(1, "present_position") == 2600 and bus.read_field(1, "moving") == 0


def test_goal_outside_the_angle_limits_is_refused_by_the_servo(emu):
    with _bus(emu) as bus:
        bus.write_field(1, "min_position", 1900)
        bus.write_field(1, "max_position", 2200)
        with pytest.raises(HardwareError, match="angle_limit|data_limit"):
            bus.write_field(1, "goal_position", 2300)
        assert emu.servos[1].rejected_goals == [2300]
        assert bus.read_field(1, "goal_position") == 2048


def test_p2_eeprom_is_locked_while_torque_is_on():
    with Emulator(2, ids=(1,), return_delay_us=0) as emu, _bus(emu) as bus:
        bus.write_field(1, "torque_enable", 1)
        with pytest.raises(HardwareError, match="access"):
            bus.write_field(1, "max_position", 3000)
        bus.write_field(1, "torque_enable", 0)
        bus.write_field(1, "max_position", 3000)
        assert bus.read_field(1, "max_position") == 3000


def test_status_return_level_zero_answers_only_ping(emu):
    with _bus(emu) as bus:
        f = bus.table["status_return_level"]
        bus.sync_write(f.address, f.size, {1: 0})  # no reply expected, whatever the level
        (st,) = bus.transact(1, dx.PING, retries=0)  # PING always answers
        assert st.id == 1 and st.error == 0
        with pytest.raises(BusTimeout):
            bus.read_field(1, "led", retries=0, timeout_s=0.05)


def test_overload_shows_in_every_status(emu):
    with _bus(emu) as bus:
        emu.inject("overload", 2)
        p = bus.table["present_position"]
        pk = bus.read_many(p.address, p.size, [1, 2])
        assert pk[0].faults() == []
        assert ("overload" in pk[1].faults()) if emu.protocol == 1 else (pk[1].faults() == ["hardware_alert"])
        if emu.protocol == 2:
            assert dx.hardware_error_faults(bus.read_field(2, "hardware_error")) == ["overload"]
            bus.reboot(2)
            assert bus.read_field(2, "hardware_error") == 0


def test_corrupted_answers_raise_checksum_error_and_retries_recover(emu):
    with _bus(emu, retries=1) as bus:
        emu.inject("corrupt", 1, count=1)
        assert bus.read_field(1, "id") == 1  # the retry gets a clean answer
        assert bus.stats.retries == 1
        emu.inject("corrupt", 1, count=-1)
        with pytest.raises(BusChecksumError, match="corrupted"):
            bus.read_field(1, "id", retries=0)


def test_muted_servo_breaks_the_bulk_read_chain(emu):
    with _bus(emu) as bus:
        emu.inject("mute", 1)
        p = bus.table["present_position"]
        with pytest.raises(BusTimeout, match="2 status packets|did not answer"):
            bus.read_many(p.address, p.size, [1, 2], retries=0, timeout_s=0.05)


def test_slow_answer_times_out_and_the_late_bytes_do_not_confuse_the_next_read(emu):
    """An answer 300 ms late against a 10 ms timeout (a 290 ms pause would be needed to see it in
    time); then, once the emulator has written the late answer, the next read must not take it."""
    with _bus(emu, timeout_s=0.01) as bus:
        emu.inject("slow", 1, delay_s=0.3)
        out0 = emu.bytes_out
        with pytest.raises(BusTimeout):
            bus.read_field(1, "id")
        emu.clear(1)
        _wait_for_output(emu, out0)  # the late answer (id = 1) is in the pty now and must be discarded
        assert bus.read_field(1, "led", timeout_s=PATIENT_S) == 0 and bus.read_field(2, "id", timeout_s=PATIENT_S) == 2


def test_banner_before_an_answer_is_skipped(emu):
    with _bus(emu) as bus:
        emu.inject("banner")
        assert bus.read_field(2, "id") == 2
        assert bus.parser.garbage_bytes > 20


def test_vanished_port_is_named(emu):
    with _bus(emu) as bus:
        emu.inject("vanish")
        with pytest.raises(PortVanished, match="vanished"):
            bus.read_field(1, "id", retries=0)


def test_missing_port_is_a_one_line_error():
    with pytest.raises(PortError, match="does not exist.*--port sim"):
        Bus("/dev/ttyESPIN_NOPE", 1_000_000, 1)


def test_bad_bus_and_emulator_arguments_are_config_errors():
    # checked before the port is opened
    with pytest.raises(ConfigError, match="--protocol must be 1 or 2"):
        Bus("/dev/ttyESPIN_NOPE", 1_000_000, 3)
    with pytest.raises(ConfigError, match="timeout must be > 0"):
        Bus("/dev/ttyESPIN_NOPE", 1_000_000, 1, timeout_s=0)
    with pytest.raises(ConfigError, match="retries must be >= 0"):
        Bus("/dev/ttyESPIN_NOPE", 1_000_000, 1, retries=-1)
    with pytest.raises(ConfigError, match="protocol must be 1 or 2"):
        Emulator(3)
    with Emulator(1) as emu, pytest.raises(ConfigError, match="unknown fault 'bogus'"):
        emu.inject("bogus", 1)


def test_busy_port_is_named():
    with Emulator(1) as emu, Bus(emu.port, 1_000_000, 1):
        with pytest.raises(PortError, match="busy"):
            Bus(emu.port, 1_000_000, 1)


def test_eacces_from_pyserial_names_dialout():
    """The mapping itself, on the exception pyserial raises when open() fails with EACCES."""
    e = serial.SerialException(errno.EACCES, "could not open port /dev/ttyACM0: [Errno 13] Permission denied: "
                                             "'/dev/ttyACM0'")
    err = open_error("/dev/ttyACM0", e)
    assert isinstance(err, PortError) and "no permission to open /dev/ttyACM0" in str(err) and "dialout" in str(err)
    assert "busy" in str(open_error("/dev/x", serial.SerialException(errno.EBUSY, "Device or resource busy")))
    assert "does not exist" in str(open_error("/dev/x", serial.SerialException(errno.ENOENT, "No such file")))


def test_no_permission_names_dialout():
    """A pty only its owner may open, opened by another user: as root, with the effective user
    switched to 'nobody' for the open (os.access checks the real user, so the OS refusal reaches
    pyserial's open() and our mapping); otherwise with the pty's mode set to 0."""
    with Emulator(1) as emu:
        if os.geteuid() == 0:
            os.chown(emu.port, 0, 0)
            os.chmod(emu.port, 0o600)
            os.seteuid(65534)
            try:
                with pytest.raises(PortError, match="no permission .*dialout"):
                    Bus(emu.port, 1_000_000, 1)
            finally:
                os.seteuid(0)
        else:
            os.chmod(emu.port, 0)
            with pytest.raises(PortError, match="no permission .*dialout"):
                Bus(emu.port, 1_000_000, 1)


def test_wrong_baud_or_protocol_names_what_was_tried():
    with Emulator(2, ids=(1,), baud=1_000_000, return_delay_us=0) as emu:
        # P1 packets to P2 servos: silence, at any baud
        with pytest.raises(PortError, match=r"tried P1@57600, P1@1000000\)"):
            probe(emu.port, [1], [57_600, 1_000_000], [1], timeout_s=0.01)
        # the right protocol at the wrong baud: the servos see framing garbage and stay silent
        with pytest.raises(PortError, match=r"tried P2@57600\)"):
            probe(emu.port, [1], [57_600], [2], timeout_s=0.01)
        assert emu.wrong_baud_bytes > 0
        # silence above cannot be a pause's fault; the answer below gets a pause-proof timeout
        assert probe(emu.port, [1], [57_600, 1_000_000], [1, 2], timeout_s=PATIENT_S) == (1_000_000, 2)


def test_ftdi_latency_is_none_for_a_pty(emu):
    assert ftdi_latency_ms(emu.port) is None


def test_ftdi_latency_timer_of_16ms_is_warned_about(monkeypatch, tmp_path):
    """The sysfs tree of an FTDI adapter, built for the pty's name: 16 ms gives the warning."""
    with Emulator(1) as emu:
        d = tmp_path / os.path.basename(os.path.realpath(emu.port))
        d.mkdir()
        (d / "latency_timer").write_text("16\n")
        assert ftdi_latency_ms(emu.port, sysfs=tmp_path) == 16
        monkeypatch.setattr(busmod, "USB_SERIAL_SYSFS", tmp_path)
        with pytest.warns(FtdiLatencyWarning, match="16 ms latency timer.*echo 1"):
            Bus(emu.port, 1_000_000, 1).close()
        (d / "latency_timer").write_text("1\n")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            Bus(emu.port, 1_000_000, 1).close()


@pytest.mark.parametrize("protocol", [1, 2])
def test_the_emulated_stage_turns_many_times_reports_its_load_and_stalls(protocol):
    """The third axis on the emulator's clock: multi-turn goals (P1: both angle limits 4095; P2:
    extended position mode), the offset that homing writes, the load of a free move and of a
    stall (the axis stays put, the load rises to the torque cap)."""
    clock = ManualClock()
    with Emulator(protocol, ids=(3,), return_delay_us=0, clock=clock) as emu, _bus(emu) as bus:
        signed = (lambda r: servo_facts.signed16(r)) if protocol == 1 else (lambda r: r)
        with pytest.raises(HardwareError, match="angle_limit|data_limit"):
            bus.write_field(3, "goal_position", 20000)  # joint / one-turn position mode: refused
        if protocol == 1:
            bus.write_field(3, "min_position", 4095)
            bus.write_field(3, "max_position", 4095)
            offset = "multi_turn_offset"
        else:
            bus.write_field(3, "operating_mode", servo_facts.extended_position_mode())
            offset = "homing_offset"
        bus.write_field(3, offset, -2048)  # homed: it reads 0 where it stands
        assert signed(bus.read_field(3, "present_position")) == 0
        bus.write_field(3, "torque_limit" if protocol == 1 else "goal_pwm", 614 if protocol == 1 else 531)  # 60 %
        bus.write_field(3, "speed", 100)
        bus.write_field(3, "torque_enable", 1)
        bus.write_field(3, "goal_position", -20000)  # five turns back: fine in multi-turn mode
        clock.t += 1.0
        speed = servo_facts.speed_ticks_per_s(protocol, 100)
        p = bus.table["present_position"]
        assert signed(bus.read_field(3, "present_position")) == round(-speed * 1.0)
        load = servo_facts.load_percent(protocol, dx.from_le(bus.read(3, bus.table["present_load"].address, 2)))
        assert load == pytest.approx(-8.0, abs=0.1)  # a free move, in the negative direction
        emu.inject("stall", 3)
        clock.t += 1.0
        assert signed(bus.read_field(3, "present_position")) == round(-speed * 1.0)  # blocked where it was
        load = servo_facts.load_percent(protocol, dx.from_le(bus.read(3, bus.table["present_load"].address, 2)))
        assert load == pytest.approx(-60.0, abs=0.2)
        emu.clear(3)
        clock.t += 100.0
        assert signed(bus.read_field(3, "present_position")) == -20000 and p.size in (2, 4)
