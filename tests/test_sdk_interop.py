"""Feetech's official Python SDK (feetech-servo-sdk 1.0.0, ``scservo_sdk``) against ``spiderbot-rt
sim-bus`` over real pseudo-terminals: the emulated firmware must satisfy a third-party client."""

import os
import signal
import subprocess
import sys

import pytest

sdk = pytest.importorskip("scservo_sdk")

from conftest import CONFIG  # noqa: E402


@pytest.fixture(scope="module")
def ptys():
    proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.cli", "sim-bus", "--config", CONFIG],
                            stdout=subprocess.PIPE, text=True)
    lines = [proc.stdout.readline().split() for _ in range(2)]
    yield dict(lines)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0


def _port(path):
    ph = sdk.PortHandler(path)
    assert ph.openPort() and ph.setBaudRate(1_000_000)
    return ph


@pytest.mark.realtime
def test_sim_bus_prints_one_pty_per_bus(ptys):
    assert set(ptys) == {"left", "right"}
    assert all(os.path.exists(p) for p in ptys.values())


@pytest.mark.realtime
def test_sts_ping_read_write_sync_read_sync_write(ptys):
    ph = _port(ptys["left"])
    try:
        pk = sdk.PacketHandler(0)  # STS: little-endian
        model, comm, err = pk.ping(ph, 2)
        assert comm == sdk.COMM_SUCCESS and model == 777 and err == 0
        pos, comm, err = pk.read2ByteTxRx(ph, 2, 56)
        assert comm == sdk.COMM_SUCCESS and pos == 2048
        comm, err = pk.write1ByteTxRx(ph, 2, 40, 1)
        assert comm == sdk.COMM_SUCCESS
        comm, err = pk.write2ByteTxRx(ph, 2, 46, 0)
        assert comm == sdk.COMM_SUCCESS

        gw = sdk.GroupSyncWrite(ph, pk, 42, 2)
        for sid in (2, 4, 6):
            gw.addParam(sid, [sdk.SCS_LOBYTE(2100), sdk.SCS_HIBYTE(2100)])
        assert gw.txPacket() == sdk.COMM_SUCCESS
        for sid in (4, 6):
            pk.write1ByteTxRx(ph, sid, 40, 1)
        assert gw.txPacket() == sdk.COMM_SUCCESS
        import time
        time.sleep(0.2)
        gr = sdk.GroupSyncRead(ph, pk, 56, 2)
        for sid in (2, 4, 6):
            assert gr.addParam(sid)
        assert gr.txRxPacket() == sdk.COMM_SUCCESS
        for sid in (2, 4, 6):
            assert gr.isAvailable(sid, 56, 2)
            assert gr.getData(sid, 56, 2) == 2100
    finally:
        ph.closePort()


@pytest.mark.realtime
def test_scs_ping_read_write(ptys):
    ph = _port(ptys["right"])
    try:
        pk = sdk.PacketHandler(1)  # SCS: big-endian
        model, comm, err = pk.ping(ph, 7)
        assert comm == sdk.COMM_SUCCESS and model == 1295
        pos, comm, err = pk.read2ByteTxRx(ph, 7, 56)
        assert comm == sdk.COMM_SUCCESS and pos == 512
        comm, err = pk.write2ByteTxRx(ph, 7, 46, 700)
        assert comm == sdk.COMM_SUCCESS
        speed, comm, _ = pk.read2ByteTxRx(ph, 7, 46)
        assert comm == sdk.COMM_SUCCESS and speed == 700
        # the SDK reports a timeout for an absent ID instead of hanging
        _, comm, _ = pk.ping(ph, 77)
        assert comm != sdk.COMM_SUCCESS
    finally:
        ph.closePort()


def test_servo_ping_read_write_cli():
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    run = lambda *a: CliRunner().invoke(main, ["servo", *a, "--port", "sim://left", "--config", CONFIG])  # noqa: E731
    r = run("ping", "1", "2", "77")
    assert r.exit_code == 1  # 77 does not answer
    assert "1: model 1295 (sc15)" in r.output and "2: model 777 (st3215)" in r.output and "77: no reply" in r.output
    r = run("read", "2", "present_position", "lock")
    assert r.exit_code == 0 and "present_position (56): 2048" in r.output and "lock (55): 1" in r.output
    r = run("write", "2", "max_temperature", "60", "--yes")
    assert r.exit_code == 0 and "max_temperature := 60" in r.output
    r = run("read", "2", "no_such_register")
    assert r.exit_code == 2 and "STS servos have no register 'no_such_register'" in r.output
