"""The UNO Q bridge transport over the simulated arduino-router + 115200-baud link + sketch
(spiderbot_rt.sim.bridge), backed by the register-level simulated MPU-6050; and once over a real unix
socket for the connection errors."""

import errno
import socket
import threading

import msgpack
import numpy as np
import pytest

from spiderbot_rt.imu import registers as R
from spiderbot_rt.imu.msgpack_rpc import pack, request, unpacker
from spiderbot_rt.imu.mpu6050 import MPU6050
from spiderbot_rt.imu.transports import BridgeI2C
from spiderbot_rt.sim.bridge import SimRouter


@pytest.fixture
def router(world, clock):
    return SimRouter(clock, world.imu)


@pytest.fixture
def client(router, clock):
    c = BridgeI2C("sim", connect=router.connect, clock=clock)
    yield c
    c.close()


def started(client, config, clock):
    dev = MPU6050(client, config.imu, clock)
    dev.start()
    return dev


def test_streaming_unpacker_takes_split_messages():
    u = unpacker()
    data = request(7, "imu_read", [0x68, 0x75, 1]) + pack([2, "imu", [1, 0, 0, 0, 0x68, b"\x01" * 48, b""]])
    got = []
    for i in range(0, len(data), 5):  # arrives in pieces, as from a socket
        u.feed(data[i:i + 5])
        got += list(u)
    assert got[0] == [0, 7, "imu_read", [0x68, 0x75, 1]]
    assert got[1][2][5] == b"\x01" * 48


def test_driver_runs_unchanged_over_the_bridge_with_no_exchange_per_tick(client, router, config, clock):
    dev = started(client, config, clock)
    assert dev.part == "MPU-6050"
    for _ in range(10):
        clock.advance_ns(20_000_000)
        dev.read()
    calls, down = client.calls, router.calls_forwarded
    samples = 0
    for _ in range(100):  # two seconds: includes two once-a-second health checks
        clock.advance_ns(20_000_000)
        t0 = clock.now_ns()
        r = dev.read()
        samples += r.samples
        assert clock.now_ns() == t0  # the tick never waits on the link
    # the MCU's batches and the ticks run on separate clocks: a tick takes 0, 4 or 8 samples
    assert r.healthy and 390 <= samples <= 410
    assert np.allclose(r.projected_gravity, [0, 0, -1], atol=0.02)
    assert client.calls == calls and router.calls_forwarded == down  # nothing sent to the MCU on a tick
    assert client.lost_batches == 0
    # the link carries one ~90-byte batch per 20 ms at 115200 baud: under half of its capacity
    assert router.bytes_up / 2.0 * 10 / 115200 < 0.5


def test_i2c_failure_in_a_batch_is_an_errno_not_zeros(client, world, config, clock):
    dev = started(client, config, clock)
    clock.advance_ns(20_000_000)
    assert dev.read().healthy
    world.imu.faults.errno, world.imu.faults.count = errno.EIO, 1
    clock.advance_ns(20_000_000)
    r = dev.read()
    assert not r.healthy and "EIO" in r.reason
    for _ in range(3):
        clock.advance_ns(20_000_000)
        r = dev.read()
    assert r.healthy


def test_failed_write_raises_with_its_errno(client, world, config, clock):
    """Zephyr's Wire reports only failure (endTransmission 1, requestFrom 0): every I2C error is EIO,
    whatever the chip did (a NAK from a wrong address included)."""
    started(client, config, clock)
    world.imu.faults.errno, world.imu.faults.count = errno.ENXIO, 1
    with pytest.raises(OSError) as e:
        client.write_byte_data(0x68, R.SMPLRT_DIV, 4)
    assert e.value.errno == errno.EIO
    with pytest.raises(OSError) as e:
        client.read_byte_data(0x69, R.CONFIG)  # wrong address: a NAK on the MCU's I2C
    assert e.value.errno == errno.EIO


def test_the_transport_never_sends_what_would_wedge_rpclite(client, router, config, clock):
    """An unbound method, wrong parameters or an oversized request are refused here, before a byte
    goes to the router (RPClite would leave such a request at the head of its buffer for good)."""
    started(client, config, clock)
    sent = router.calls_forwarded
    cases = [(("imu_reboot",), errno.ENOSYS), (("$/cancelRequest", 1), errno.ENOSYS),
             (("imu_read", 0x68, 0x75), errno.EINVAL), (("imu_read", 0x68, 0x75, 1, 2), errno.EINVAL),
             (("imu_read", 0x68, 0x75, "one"), errno.EINVAL), (("imu_read", 0x68, 0x75, True), errno.EINVAL),
             (("imu_write", 0x68, 0x00, b"\x00" * 300), errno.EMSGSIZE)]
    for args, code in cases:
        with pytest.raises(OSError) as e:
            client.call(*args)
        assert e.value.errno == code, args
    assert router.calls_forwarded == sent and not router.mcu.wedged
    assert client.call("imu_read", 0x68, R.WHO_AM_I, 1) == b"\x68"


def test_router_and_rpclite_error_codes_map_to_errno():
    from spiderbot_rt.imu.msgpack_rpc import errno_for
    assert errno_for([2, "method x not available"])[0] == errno.ENODEV
    assert errno_for([5, "route already exists: imu"])[0] == errno.EEXIST
    assert errno_for([0xFD, "Wrong type parameter in position: 2"])[0] == errno.EINVAL
    assert errno_for([0xFE, "x"])[0] == errno.ENOSYS
    assert errno_for([6, "buffer limit"])[0] == errno.EPROTO   # no such code in arduino-router


def test_sketch_not_running_is_a_clear_error(router, clock, config):
    router.mcu_alive = False
    c = BridgeI2C("sim", connect=router.connect, clock=clock)
    with pytest.raises(OSError) as e:
        c.read_byte_data(0x68, R.WHO_AM_I)
    assert e.value.errno == errno.ETIMEDOUT and "sketch" in e.value.strerror


def test_second_client_cannot_steal_the_stream(client, router, config, clock):
    started(client, config, clock)
    other = BridgeI2C("sim", connect=router.connect, clock=clock)
    with pytest.raises(OSError) as e:
        other.read_byte_data(0x68, R.WHO_AM_I)
    assert e.value.errno == errno.EBUSY


def test_router_restart_reconnects(client, router, config, clock):
    dev = started(client, config, clock)
    clock.advance_ns(20_000_000)
    assert dev.read().healthy
    router.restart(downtime_s=0.15)  # Restart=always; the unit comes back after RestartSec
    bad = 0
    for _ in range(50):
        clock.advance_ns(20_000_000)
        if not dev.read().healthy:
            bad += 1
    r = dev.read()
    assert bad >= 3 and r.healthy, r.reason
    assert client.reconnects == 2 and dev.health.reinits >= 1


def test_malformed_stream_is_oserror_only(client, router, config, clock):
    started(client, config, clock)
    conn = router.routes["imu"]
    conn._deliver(clock.now_ns(), pack([2, "imu", ["not", "a", "batch"]]))
    with pytest.raises(OSError) as e:
        client.read_byte_data(0x68, R.INT_STATUS)
    assert e.value.errno == errno.EPROTO
    client.close()
    started(client, config, clock)
    conn = router.routes["imu"]
    conn._deliver(clock.now_ns(), b"\xc1" * 4)  # never-used msgpack byte: the decoder raises
    with pytest.raises(OSError) as e:
        client.read_byte_data(0x68, R.INT_STATUS)
    assert e.value.errno == errno.EPROTO


def test_absent_router_is_a_clear_error(tmp_path):
    client = BridgeI2C(str(tmp_path / "nothing.sock"))
    with pytest.raises(OSError, match="arduino-router at") as e:
        client.read_byte_data(0x68, 0x75)
    assert e.value.errno in (errno.ENOENT, errno.ECONNREFUSED)


@pytest.mark.realtime
def test_real_socket_reconnects_after_the_router_closes(tmp_path):
    """A minimal router on a real unix socket: it answers $/register, pushes batches, and the first
    connection is closed under the client (EPIPE/ECONNRESET), as a router restart does."""
    path = str(tmp_path / "router.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(2)
    served = []

    def serve():
        for n in range(2):
            conn, _ = srv.accept()
            with conn:
                try:
                    u = msgpack.Unpacker(raw=False)
                    u.feed(conn.recv(4096))
                    msg = next(u)
                    conn.sendall(pack([1, msg[1], None, True]))
                    for s in range(3):
                        conn.sendall(pack([2, "imu", [s, 0, 0, 0x01, 0x68, b"\x00\x01" * 6, b"\x00" * 14]]))
                    served.append(n)
                    if n == 1:
                        threading.Event().wait(0.5)
                except OSError:
                    pass  # the client may be done (and closed) before the last batch is written

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    client = BridgeI2C(path, timeout_s=1.0, stale_ms=5000)
    try:
        assert client.read_byte_data(0x68, R.WHO_AM_I) == 0x68
        t_wait = threading.Event()
        t_wait.wait(0.1)
        # the first connection is gone: the next read reconnects and registers again
        assert client.read_byte_data(0x68, R.WHO_AM_I) == 0x68
        assert client.reconnects == 2
    finally:
        client.close()
        srv.close()
        t.join(2)


def test_simulated_link_runs_at_115200_baud(client, router, config, clock):
    """A configuration call costs its bytes at 10 bits per byte each way, queued behind a batch the MCU
    is sending at the time (the MCU->Linux direction is shared)."""
    started(client, config, clock)
    clock.advance_ns(20_000_000)
    client.poll()
    req = len(request(1, "imu_write", [0x68, R.SMPLRT_DIV, b"\x04"]))
    resp = len(pack([1, 1, None, [True, 0, b""]]))
    t0 = clock.now_ns()
    client.write_byte_data(0x68, R.SMPLRT_DIV, 4)
    took = clock.now_ns() - t0
    assert took >= (req + resp) * 10 * 1e9 / 115200
    # at most the loop() iteration in progress in the way: its I2C burst and a notify of <= 130 bytes
    assert took < (req + resp + 130) * 10 * 1e9 / 115200 + 4e6
    assert router.bytes_up * 10 / router.baud / (clock.now_ns() / 1e9) < 0.5  # link share so far


def test_transport_survives_the_real_units_three_second_restart(client, router, config, clock):
    """arduino-router.service has Restart=always, RestartSec=3: every read fails (OSError only) for
    about 3 s, then the transport is connected and streaming again."""
    started(client, config, clock)
    t_restart = clock.now_ns()
    router.restart(downtime_s=3.0)
    errors = set()
    for _ in range(200):  # 4 s of 20 ms ticks
        clock.advance_ns(20_000_000)
        try:
            client.read_byte_data(0x68, R.INT_STATUS)
            ok_at = clock.now_ns()
            break
        except OSError as e:
            errors.add(e.errno)
    assert errors and errors <= {errno.ECONNREFUSED, errno.ECONNRESET, errno.EPIPE, errno.ETIMEDOUT}
    # the sketch's watchdog rebooted the MCU (a $/register was lost) and setup() waits for the router
    assert 3.0 <= (ok_at - t_restart) / 1e9 < 4.2 and client.reconnects >= 2
    assert client.read_byte_data(0x68, R.WHO_AM_I) == 0x68


@pytest.mark.realtime
def test_the_simulated_router_on_a_real_unix_socket_streams_to_the_driver(config, tmp_path):
    """``sim-bus --imu-socket``: the bridge transport as the daemon uses it on the board (a real stream
    socket, real time), the sensor and sketch in the server's thread; a router restart is survived."""
    import time
    from spiderbot_rt.sim.router_server import UnixRouter
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import RealClock
    clock = RealClock()
    world = SimWorld(config, clock, register=False)
    path = str(tmp_path / "router.sock")
    server = UnixRouter(world.router, path).start()
    bus = BridgeI2C(path)
    try:
        dev = MPU6050(bus, config.imu, clock)
        dev.start()
        samples = 0
        for _ in range(10):
            time.sleep(0.02)
            r = dev.read()
            assert r.healthy, r.reason
            samples += r.samples
        assert samples >= 10 * 0.02 * config.imu.sample_rate_hz * 0.5   # the FIFO's frames arrive
        assert abs(float(np.linalg.norm(r.accel)) - R.G) < 0.5          # a robot at rest: gravity
        batches = bus.batches
        world.router.restart(downtime_s=0.1)   # arduino-router restarts: connection closed, routes gone
        time.sleep(0.3)
        for _ in range(20):
            time.sleep(0.02)
            r = dev.read()
        assert r.healthy, r.reason
        assert bus.reconnects == 2 and bus.batches > batches
    finally:
        bus.close()
        server.stop()


def test_the_simulated_router_never_deletes_what_is_not_its_stale_socket(config, tmp_path):
    from spiderbot_rt.sim.router_server import UnixRouter
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import RealClock
    world = SimWorld(config, RealClock(), register=False)
    precious = tmp_path / "spiderbot.yaml"
    precious.write_text("robot: x\n")
    with pytest.raises(OSError, match="not a socket"):
        UnixRouter(world.router, str(precious))
    assert precious.read_text() == "robot: x\n"
    path = str(tmp_path / "r.sock")
    live = UnixRouter(world.router, path).start()
    try:
        with pytest.raises(OSError, match="served by another process"):   # arduino-router's own, say
            UnixRouter(world.router, path)
    finally:
        live.stop()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(path)
    stale.close()                       # a socket file left behind by a server that is gone
    UnixRouter(world.router, path).stop()
