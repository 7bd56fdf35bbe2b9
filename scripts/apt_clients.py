#!/usr/bin/env python3
"""Drives an APT emulator's pty with third-party Thorlabs clients.

    python3 scripts/apt_clients.py PORT CLIENT

PORT is the pty path `allphotons emulate apt` prints (or the in-process emulator of
sim-devices/tests/apt_clients.rs); CLIENT is one of

- `pylablib`: pylablib's `Thorlabs.KinesisMotor` as a standalone unit (dest 0x50, channel 1);
- `pylablib-rack`: the same with `is_rack_system=True` (info at 0x11, channel c at 0x20 + c),
  on every channel the emulator reports;
- `tad-kdc101`: thorlabs_apt_device's `KDC101` (0x50, polled MOT_REQ_DCSTATUSUPDATE);
- `tad-bbd`: thorlabs_apt_device's `BBD201` / `BBD202` / `BBD203` for 1 / 2 / 3 axes (bays
  0x21.., HW_START_UPDATEMSGS and keepalives).

Each reads the controller's info and status, homes, moves absolute and relative and reads
the position back, reads (and with pylablib sets) the velocity, jog and home parameters. It
prints one `ok ...` line per step and exits 0, or prints the failure and exits 1. A watchdog
ends it with exit 2 after 60 s, so a client waiting for a reply that never comes fails
instead of hanging. Positions are in encoder counts (the emulator's 34 554.96 per mm).

Needs the clients in a Python environment: `scripts/apt-clients.sh --venv` makes one in .venv.
"""

import sys
import threading
import time
import os

COUNTS_PER_MM = 34554.96


def ok(msg):
    print("ok " + msg, flush=True)


def near(a, b, tol=2):
    return abs(a - b) <= tol


def wait(cond, what, timeout=10.0):
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("timed out waiting for " + what)
        time.sleep(0.02)


def pty_has_no_modem_lines():
    """A pty has no RTS line: pyserial's ioctl for it fails with ENOTTY. pylablib toggles RTS
    when it opens a Kinesis device (`_cycle_rts`); on a pty that toggle is skipped."""
    import errno
    import serial.serialposix as sp

    def tolerant(update):
        def f(self):
            try:
                update(self)
            except OSError as e:
                if e.errno != errno.ENOTTY:
                    raise

        return f

    sp.Serial._update_rts_state = tolerant(sp.Serial._update_rts_state)
    sp.Serial._update_dtr_state = tolerant(sp.Serial._update_dtr_state)


def run_pylablib(port, rack):
    from pylablib.devices import Thorlabs

    pty_has_no_modem_lines()

    # ("serial", port): a pty path is a serial port, not an FTDI serial number.
    m = Thorlabs.KinesisMotor(("serial", port), scale="step", is_rack_system=rack)
    try:
        info = m.get_device_info()
        ok(f"info model={info.model_no} serial={info.serial_no} channels={info.nchannels} fw={info.fw_ver}")
        channels = list(range(1, info.nchannels + 1)) if rack else [1]
        for ch in channels:
            status = m.get_status(channel=ch)
            assert "enabled" in status, status
            ok(f"ch{ch} status={status} position={m.get_position(channel=ch)}")
            m.home(sync=True, force=True, channel=ch, timeout=10)
            assert m.is_homed(channel=ch)
            assert near(m.get_position(channel=ch), 0), m.get_position(channel=ch)
            ok(f"ch{ch} homed position={m.get_position(channel=ch)}")
            target = round(2.5 * COUNTS_PER_MM * ch)
            m.move_to(target, channel=ch)
            m.wait_move(channel=ch, timeout=10)
            assert near(m.get_position(channel=ch), target), m.get_position(channel=ch)
            m.move_by(-1000, channel=ch)
            m.wait_move(channel=ch, timeout=10)
            assert near(m.get_position(channel=ch), target - 1000)
            ok(f"ch{ch} moved to {target}, by -1000: position={m.get_position(channel=ch)}")
            vp = m.get_velocity_parameters(channel=ch)
            assert vp.max_velocity > 0, vp
            # The scale is "step": velocities are in device units over the model's time unit;
            # half the speed, read back.
            half = vp.max_velocity / 2
            vp2 = m.setup_velocity(max_velocity=half, channel=ch)
            assert abs(vp2.max_velocity - half) / half < 1e-3, (vp2, half)
            ok(f"ch{ch} velocity {vp} -> {vp2}")
            jp = m.get_jog_parameters(channel=ch)
            jp2 = m.setup_jog(step_size=2000, channel=ch)
            assert near(jp2.step_size, 2000, 0), jp2
            ok(f"ch{ch} jog {jp} -> step {jp2.step_size}")
            hp = m.get_homing_parameters(channel=ch)
            ok(f"ch{ch} homing {hp}")
            gm = m.get_gen_move_parameters(channel=ch)
            ok(f"ch{ch} gen move {gm}")
            before = m.get_position(channel=ch)
            m.jog("+", kind="builtin", channel=ch)
            m.wait_move(channel=ch, timeout=10)
            assert near(m.get_position(channel=ch), before + 2000), m.get_position(channel=ch)
            ok(f"ch{ch} jog + : {before} -> {m.get_position(channel=ch)}")
    finally:
        m.close()


def run_tad(port, kind, axes):
    import thorlabs_apt_device as tad

    if kind == "kdc101":
        dev = tad.KDC101(serial_port=port, home=True)
        bays = [0]
    else:
        cls = {1: tad.BBD201, 2: tad.BBD202, 3: tad.BBD203}[axes]
        dev = cls(serial_port=port, home=True)
        bays = list(range(axes))
    # thorlabs_apt_device 0.3.8 reads in its event loop until a read times out (its port
    # timeout, 0.1 s), and only then runs the commands and keepalives queued behind the reads.
    # A controller that sends its status updates every 100 ms (two bays: two at a time) can
    # land every read inside that timeout and starve the loop: seen against the emulator as
    # 12 s without a byte from the client, then every queued message at once, and a move
    # that "never arrives". A timeout well under the update period lets the loop run.
    dev._port.timeout = 0.02
    try:
        for b in bays:
            st = dev.status_[b][0]
            # home=True: enable, then home 1 s later; homing is reported by the status.
            wait(lambda: st["homed"] and not st["homing"], f"bay {b} homed", 15)
            ok(f"bay{b} homed status position={st['position']} enabled={st['channel_enabled']} from 0x{st['source']:02x}")
        for b in bays:
            vp = dev.velparams_[b][0]
            wait(lambda: vp["max_velocity"] > 0, f"bay {b} velocity parameters")
            hp = dev.homeparams_[b][0]
            wait(lambda: hp["home_velocity"] > 0, f"bay {b} home parameters")
            jp = dev.jogparams_[b][0]
            wait(lambda: jp["step_size"] > 0, f"bay {b} jog parameters")
            ok(f"bay{b} velparams max={vp['max_velocity']} accel={vp['acceleration']} home={hp['home_velocity']} jog step={jp['step_size']}")
        for b in bays:
            st = dev.status_[b][0]
            target = round(3.0 * COUNTS_PER_MM * (b + 1))
            dev.move_absolute(target, bay=b)
            wait(lambda: near(st["position"], target) and not (st["moving_forward"] or st["moving_reverse"]),
                 f"bay {b} at {target}")
            dev.move_relative(-500, bay=b)
            wait(lambda: near(st["position"], target - 500), f"bay {b} at {target - 500}")
            ok(f"bay{b} moved to {target}, by -500: position={st['position']}")
    finally:
        dev.close()
        time.sleep(0.3)


def main():
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 64
    port, client = sys.argv[1], sys.argv[2]
    axes = int(os.environ.get("APT_AXES", "1"))

    def watchdog():
        time.sleep(60)
        print(f"FAILED {client}: still running after 60 s (a reply that never came?)", flush=True)
        os._exit(2)

    threading.Thread(target=watchdog, daemon=True).start()
    try:
        if client == "pylablib":
            run_pylablib(port, rack=False)
        elif client == "pylablib-rack":
            run_pylablib(port, rack=True)
        elif client == "tad-kdc101":
            run_tad(port, "kdc101", axes)
        elif client == "tad-bbd":
            run_tad(port, "bbd", axes)
        else:
            print(f"unknown client {client!r}", file=sys.stderr)
            return 64
    except Exception as e:  # report any client failure as a failed check
        import traceback

        traceback.print_exc()
        print(f"FAILED {client}: {type(e).__name__}: {e}", flush=True)
        return 1
    print(f"PASSED {client}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
