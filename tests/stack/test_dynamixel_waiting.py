"""WinchBus's port handler waits on the file descriptor for replies; failed sync reads drain their replies.

The port handler is exercised on a bare pseudo-terminal pair (bytes written to the master side are
what a device would answer); the bus behaviour against the XM430 emulator in its own process.
"""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

sdk = pytest.importorskip("dynamixel_sdk")

IDS = (1, 2, 3)
ZERO = (1.0, 1.3, 1.0)


@pytest.fixture()
def pty_port():
    from stack.devices.dynamixel import _waiting_port_handler

    master, slave = os.openpty()
    port = _waiting_port_handler(sdk, os.ttyname(slave))
    assert port.openPort() and port.setBaudRate(1_000_000)
    yield port, master
    port.closePort()
    os.close(master)
    os.close(slave)


def test_read_waits_for_late_bytes_within_the_packet_timeout(pty_port):
    port, master = pty_port
    port.setPacketTimeoutMillis(5000.0)
    timer = threading.Timer(0.05, os.write, (master, b"\xff\xff\xfd\x00\x01"))
    timer.start()
    try:
        got = port.readPort(11)              # nothing there yet: waits on the fd, not a fixed time
    finally:
        timer.join()
    assert got == b"\xff\xff\xfd\x00\x01"


def test_read_gives_up_when_the_packet_timeout_has_run_out(pty_port):
    port, master = pty_port
    port.setPacketTimeoutMillis(20.0)
    assert port.readPort(11) == b""
    assert port.isPacketTimeout()            # the SDK's own timeout decides, as before


def test_bytes_beyond_a_read_stay_buffered_until_cleared(pty_port):
    port, master = pty_port
    port.setPacketTimeoutMillis(5000.0)
    os.write(master, bytes(range(30)))
    assert port.readPort(11) == bytes(range(11))
    assert port.getBytesAvailable() >= 19
    assert port.readPort(100) == bytes(range(11, 30))
    os.write(master, b"stale")
    assert port.readPort(2) == b"st"
    port.clearPort()                         # what the SDK does before each instruction
    assert port.getBytesAvailable() == 0
    port.setPacketTimeoutMillis(10.0)
    assert port.readPort(3) == b""


@pytest.fixture(scope="module")
def emulator():
    from sim.dynamixel.server import BusServerProcess

    # wire time on, replies one by one: a retry can go out while other motors still answer the failed read
    with BusServerProcess(IDS, 1_000_000, seed=5, burst=False) as srv:
        yield srv


def test_a_failed_sync_read_does_not_leave_replies_for_the_next_request(emulator):
    """A third of the status packets arrive with a bad CRC. A failed attempt is retried while the other
    motors are still answering it; each read must still be answered by replies to that read (so the
    sync write before it was applied), never by late replies to a failed attempt."""
    from stack.devices.dynamixel import WinchBus

    emulator.command("reset")
    bus = WinchBus(emulator.path, 1_000_000, IDS, radius_m=0.03, zero_l2_m=ZERO, direction=(1.0, -1.0, 1.0),
                   retries=30, fast_sync_read=False)      # a status packet per motor: the case at stake
    try:
        emulator.command("set_fault", name="crc_corrupt_probability", value=0.3)
        for k in range(100):
            goal = np.array(ZERO) + 0.001 * (k % 9) * np.array([1.0, -1.0, 0.5])
            sent = bus.write(goal)
            bus.read()
            assert [emulator.command("read", id=i, name="Goal_Position") for i in IDS] == sent, k
        assert bus.counters.crc_errors > 50 and bus.counters.bus_errors == 0
    finally:
        emulator.command("clear_faults")
        bus.close("torque_off")



def test_cycle_sends_the_goal_and_the_read_in_one_write_and_a_failed_write_keeps_the_old_goal(emulator):
    """cycle_ticks: GroupSyncWrite and GroupSyncRead leave in one write to the port (one USB transfer
    on an adapter); the read is answered and the goal applied. A write that fails raises BusError and
    the goal counts as not sent."""
    import serial

    from stack.devices.dynamixel import WinchBus
    from stack.errors import BusError

    emulator.command("reset")
    bus = WinchBus(emulator.path, 1_000_000, IDS, radius_m=0.03, zero_l2_m=ZERO, direction=(1.0, 1.0, 1.0),
                   retries=0)
    ser = bus._port.ser
    real_write, writes, fail = ser.write, [], [False]

    def counting_write(data):
        if fail[0]:
            raise serial.SerialException("write failed (test)")
        writes.append(bytes(data))
        return real_write(data)

    ser.write = counting_write
    try:
        ticks = [120, -80, 40]
        reading = bus.cycle_ticks(ticks)
        assert len(writes) == 1 and writes[0].count(b"\xff\xff\xfd\x00") == 2   # two packets, one write
        assert [emulator.command("read", id=i, name="Goal_Position") for i in IDS] == ticks
        assert bus.goal_ticks == tuple(ticks) and len(reading.ticks) == 3
        writes.clear()
        bus.write_ticks([121, -81, 41])
        bus.read()
        assert len(writes) == 2                                                # as before: two writes
        fail[0] = True
        with pytest.raises(BusError, match="write failed"):
            bus.cycle_ticks([500, 500, 500])
        assert bus.goal_ticks == (121, -81, 41)                                # the old goal stands
        fail[0] = False
        bus.cycle_ticks([122, -82, 42])                                        # the port works again
        assert [emulator.command("read", id=i, name="Goal_Position") for i in IDS] == [122, -82, 42]
    finally:
        ser.write = real_write
        bus.close("torque_off")


def test_cycle_with_a_failed_write_and_a_motor_alert_is_a_bus_error_and_the_goal_not_written(emulator):
    """The held-back write fails, the read's retry goes out alone and finds a motor in alert: that is
    reported as the failed write (BusError), never as a MotorFault whose goal would count as sent."""
    import serial

    from stack.devices.dynamixel import MotorFault, WinchBus
    from stack.errors import BusError

    emulator.command("reset")
    bus = WinchBus(emulator.path, 1_000_000, IDS, radius_m=0.03, zero_l2_m=ZERO, direction=(1.0, 1.0, 1.0),
                   retries=1)
    ser = bus._port.ser
    real_write, fail_next = ser.write, [False]

    def write_once_failing(data):
        if fail_next[0]:
            fail_next[0] = False
            raise serial.SerialException("write failed (test)")
        return real_write(data)

    ser.write = write_once_failing
    try:
        bus.cycle_ticks([10, 20, 30])
        written = bus.last_write_ns
        emulator.command("hardware_error", id=2, bits=0x20)
        fail_next[0] = True
        with pytest.raises(BusError, match="write failed") as info:
            bus.cycle_ticks([900, 900, 900])
        assert isinstance(info.value.__cause__, MotorFault)        # the retried read saw the alert
        assert bus.goal_ticks == (10, 20, 30) and bus.last_write_ns == written
        assert [emulator.command("read", id=i, name="Goal_Position") for i in IDS] == [10, 20, 30]
    finally:
        ser.write = real_write
        emulator.command("reset")
        bus.close("torque_off")
