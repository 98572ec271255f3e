"""``fleet ...``: see and command many robots over Zenoh (the ``fleet`` extra)."""

from __future__ import annotations

import contextlib
import json
import sys
import time

import click

from .base import _load, _wait_for_signal, main


@contextlib.contextmanager
def _fleet_errors():
    from ..fleet import FleetError
    try:
        yield
    except FleetError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)


class _Ctx:
    """The zenoh endpoints and the key, opened lazily (``fleet router`` needs neither)."""

    def __init__(self, config_path, mode, connect, listen, scout, key_file, zenoh_config=""):
        self.config_path, self.mode, self.connect, self.listen = config_path, mode, connect, listen
        self.scout, self.key_file, self.zenoh_config = scout, key_file, zenoh_config or ""
        self._session = None

    def session(self):
        from ..fleet.session import open_session
        if self._session is None:
            mode, connect, listen, zcfg = self.mode, list(self.connect), list(self.listen), self.zenoh_config
            if self.config_path:  # the robots' own fleet section: same network, same zenoh config
                fc = _load(self.config_path).fleet
                connect = connect or list(fc.connect)
                zcfg = zcfg or fc.zenoh_config
            if not connect and not listen and not self.scout:
                connect = ["tcp/127.0.0.1:7447"]  # a router on this machine
            # no --mode: the zenoh config file's, else client (peer with --scout)
            self._session = open_session(mode=mode or "", default_mode="peer" if self.scout else "client",
                                         connect=connect, listen=listen, multicast_scouting=self.scout,
                                         zenoh_config=zcfg)
        return self._session

    def key(self) -> bytes | None:
        from ..teleop.wire import load_key
        path = self.key_file
        if path is None and self.config_path:
            config = _load(self.config_path)
            path = config.teleop.key_file or None  # a robot's table holds no private key: pass --key
        return load_key(path) if path else None

    def close(self):
        if self._session is not None:
            self._session.close()


@main.group()
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="take the zenoh endpoints and the teleop key from this robot config's fleet/teleop")
@click.option("--mode", type=click.Choice(["peer", "client"]), default=None,
              help="zenoh mode (default client; peer with --scout)")
@click.option("--connect", multiple=True, metavar="ENDPOINT", help="zenoh endpoint, e.g. tcp/10.0.0.5:7447")
@click.option("--listen", multiple=True, metavar="ENDPOINT", help="zenoh endpoint to listen on")
@click.option("--scout", is_flag=True, help="use zenoh multicast scouting on the LAN (off by default)")
@click.option("--key", "key_file", default=None, type=click.Path(dir_okay=False),
              help="this operator's key (teleop keygen; its public half in the robots' teleop.keys_file), "
                   "or the shared HMAC key")
@click.option("--zenoh-config", "zenoh_config", default=None, type=click.Path(dir_okay=False),
              help="a zenoh JSON5 file applied first (TLS certificates: e.g. the shipped operator.json5)")
@click.pass_context
def fleet(ctx, config_path, mode, connect, listen, scout, key_file, zenoh_config):
    """Many robots over Zenoh: status, commands, e-stop, recording.

    Without --connect/--listen/--scout/--config this joins a zenoh router on tcp/127.0.0.1:7447."""
    ctx.obj = _Ctx(config_path, mode, connect, listen, scout, key_file, zenoh_config)
    ctx.call_on_close(ctx.obj.close)


def _view(ctx, settle: float):
    from ..fleet.client import FleetView
    view = FleetView(ctx.session())
    time.sleep(settle)  # tokens arrive at once (history); a status needs one publishing period
    return view


def _table(rows) -> str:
    lines = [f"{'robot':16s} {'alive':5s} {'state':14s} {'battery':>8s} {'rate':>6s} {'last seen':>9s}  faults"]
    for r in rows:
        bat = f"{r['battery_v']:.2f} V" if r["battery_v"] is not None else "-"
        rate = f"{r['rate_hz']:.0f}" if r["rate_hz"] is not None else "-"
        seen = f"{r['last_seen_s']:.1f} s" if r["last_seen_s"] is not None else "-"
        lines.append(f"{r['robot']:16s} {'yes' if r['alive'] else 'GONE':5s} {r['state'] or '-':14s} {bat:>8s} "
                     f"{rate:>6s} {seen:>9s}  {'; '.join(r['faults']) if r['faults'] else ''}")
    return "\n".join(lines)


@fleet.command("status")
@click.option("--json", "as_json", is_flag=True, help="one JSON list (with --watch: one per line)")
@click.option("--watch", is_flag=True, help="a live table until Ctrl-C")
@click.option("--wait", type=float, default=0.6, help="seconds to listen before the first answer")
@click.option("--expect", type=int, default=0, help="wait (up to --wait) until this many robots have a status")
@click.pass_obj
def fleet_status(obj, as_json, watch, wait, expect):
    """Every robot seen: name, state, battery, rate, faults, last seen."""
    with _fleet_errors():
        if expect:
            view = _view(obj, 0)
            view.wait(lambda v: sum(1 for n in v.alive if n in v.status) >= expect, wait)
        else:
            view = _view(obj, wait)
        while True:
            rows = view.rows()
            if as_json:
                click.echo(json.dumps(rows))
            else:
                click.echo(("\x1b[H\x1b[J" if watch and sys.stdout.isatty() else "") + _table(rows))
            if not watch:
                break
            time.sleep(1.0)


def _targets(robots: str | None, all_: bool) -> list[str] | None:
    if all_ == bool(robots):
        raise click.UsageError("give --robots a,b or --all (one of them)")
    if all_:
        return None
    from ..teleop.wire import TO_RE
    names = [r.strip() for r in robots.split(",") if r.strip()]
    bad = [r for r in names if not TO_RE.match(r)]
    if bad or not names:  # each name is signed into its datagram ("to") and is a zenoh key chunk
        raise click.BadParameter(f"robot names are 1-64 of A-Z a-z 0-9 _ -; got {bad[0] if bad else robots!r}",
                                 param_hint="--robots")
    return names


_robot_opts = [click.option("--robots", default=None, help="comma-separated robot names"),
               click.option("--all", "all_", is_flag=True, help="every robot (spiderbot/fleet/cmd)")]


def _with_robot_opts(f):
    for o in reversed(_robot_opts):
        f = o(f)
    return f


def _send(obj, targets, duration: float, rate: float, **fields) -> int:
    from ..fleet.client import Commander
    key = obj.key()
    if key is None:
        click.echo("warning: no --key: the command is unsigned (robots with a teleop key reject it)", err=True)
    cmd = Commander(obj.session(), key)
    time.sleep(0.3)  # let the session find the robots' subscribers before the first put
    n = 0
    end = time.monotonic() + duration
    while True:
        cmd.send(targets, **fields)
        n += 1
        if time.monotonic() >= end:
            return n
        time.sleep(1.0 / rate)


@fleet.command("send")
@_with_robot_opts
@click.option("--vx", type=float, default=0.0)
@click.option("--vy", type=float, default=0.0)
@click.option("--wz", type=float, default=0.0)
@click.option("--mode", type=click.Choice(["walk", "stand", "sit"]), default="walk")
@click.option("--duration", type=float, default=0.0,
              help="keep sending at --rate for this long (a robot stands 0.5 s after the last one)")
@click.option("--rate", type=float, default=25.0)
@click.pass_obj
def fleet_send(obj, robots, all_, vx, vy, wz, mode, duration, rate):
    """A velocity command to some robots or all of them (signed with --key / the config's teleop key)."""
    targets = _targets(robots, all_)
    if not 1 <= rate <= 100:
        raise click.BadParameter("must be 1..100 Hz", param_hint="--rate")
    with _fleet_errors():
        n = _send(obj, targets, duration, rate, vx=vx, vy=vy, wz=wz, mode=mode)
    click.echo(f"sent {n} command(s) to {'the whole fleet' if targets is None else ', '.join(targets)}")


@fleet.command("estop")
@_with_robot_opts
@click.option("--wait", type=float, default=1.0, help="seconds to wait for every robot to report ESTOP")
@click.pass_obj
def fleet_estop(obj, robots, all_, wait):
    """E-stop: torque off and latched until a reset. Prints which robots confirmed, and how fast."""
    targets = _targets(robots, all_)
    with _fleet_errors():
        from ..fleet.client import Commander
        key = obj.key()
        view = _view(obj, 0.3)
        expected = set(targets) if targets is not None else set(view.alive)
        cmd = Commander(obj.session(), key)
        t0 = time.time_ns()
        cmd.send(targets, estop=True, mode="stand")
        for _ in range(2):  # repeated: the latch makes repeats harmless; one lost sample must not matter
            time.sleep(0.02)
            cmd.send(targets, estop=True, mode="stand")
        view.wait(lambda v: expected <= _latched_since(v, t0).keys(), wait)
        latched = _latched_since(view, t0)
        why = _why_not(view, t0, key)
    if not expected:
        click.echo("no robot seen (none alive on this zenoh network)" if targets is None else "no robot named")
    for name in sorted(expected):
        ms = latched.get(name)
        click.echo(f"{name:16s} " + (f"ESTOP confirmed after {ms:.1f} ms" if ms is not None else
                                     f"NOT CONFIRMED: {why.get(name) or why.get('*') or 'no answer'}"))
    sys.exit(0 if expected and expected <= latched.keys() else 1)


def _why_not(view, t0_ns: int, key) -> dict[str, str]:
    """robot -> why its e-stop is not confirmed, from its acks (and '*': what holds for all)."""
    out = {}
    if key is None:
        out["*"] = ("sent unsigned (no --key, and no key in --config's teleop section): robots with teleop "
                    "keys refuse it")
    for recv_ns, ack in list(view.acks):
        if recv_ns < t0_ns or ack.get("accepted") is not False or not isinstance(ack.get("robot"), str):
            continue
        reason = str(ack.get("reason"))[:32]
        hint = {"unsigned": "refused unsigned (the robot has keys: pass --key)",
                "unknown_key": "refused: the robot's key table does not hold this key",
                "bad_sig": "refused: bad signature (wrong key file?)",
                "bad_hmac": "refused: wrong shared key",
                "wrong_robot": "refused: signed for another robot",
                "not_in_fleet": "refused: that robot is not in a fleet"}.get(reason, f"refused ({reason})")
        out.setdefault(ack["robot"], hint)
    return out


def _latched_since(view, t0_ns: int) -> dict[str, float]:
    """robot -> ms from t0 until this process had its ESTOP event (a round trip: valid across machines
    whatever their clocks)."""
    out = {}
    for recv_ns, ev in list(view.events):
        if ev.get("new") == "ESTOP" and recv_ns >= t0_ns and ev["robot"] not in out:
            out[ev["robot"]] = (recv_ns - t0_ns) / 1e6
    return out


@fleet.command("reset")
@_with_robot_opts
@click.pass_obj
def fleet_reset(obj, robots, all_):
    """Clear an e-stop or fault latch: the robots stand up again."""
    targets = _targets(robots, all_)
    with _fleet_errors():
        _send(obj, targets, 0.0, 25.0, reset=True, mode="stand")
    click.echo(f"reset sent to {'the whole fleet' if targets is None else ', '.join(targets)}")


@fleet.command("record")
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
@click.pass_obj
def fleet_record(obj, out_dir, duration):
    """Every robot's status, ticks and events into one MCAP file in OUT_DIR."""
    from ..fleet.record import record
    with _fleet_errors():
        path, counts = record(obj.session(), out_dir, duration)
    click.echo(f"{path}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))


@fleet.command("router")
@click.option("--listen", "router_listen", multiple=True, metavar="ENDPOINT",
              help="default tcp/127.0.0.1:7447 (or the --zenoh-config file's); e.g. tls/0.0.0.0:7447 for a LAN")
@click.option("--duration", type=float, default=None)
@click.pass_obj
def fleet_router(obj, router_listen, duration):
    """A zenoh router in this process (what zenohd does), for robots and operators in client mode. With
    --zenoh-config the shipped router.json5: TLS only, and only the operator's certificate may publish
    commands."""
    from ..fleet.session import open_session
    listen = list(router_listen or obj.listen or ([] if obj.zenoh_config else ["tcp/127.0.0.1:7447"]))
    with _fleet_errors():
        s = open_session(mode="router", listen=listen, connect=obj.connect, multicast_scouting=obj.scout,
                         zenoh_config=obj.zenoh_config)
    click.echo(f"zenoh router {s.zid()} listening on {', '.join(listen) or 'the config file endpoints'}", err=True)
    try:
        if duration is None:
            _wait_for_signal()
        else:
            time.sleep(duration)
    finally:
        s.close()


@fleet.command("certs")
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--router-host", "hosts", multiple=True, default=("localhost", "127.0.0.1"), show_default=True,
              help="a name or IP robots use to reach the router (its certificate must name it)")
def fleet_certs(out_dir, hosts):
    """A CA and TLS certificates for the shipped zenoh configs (router, robots, operator) in OUT_DIR."""
    from ..fleet.certs import make_fleet_certs
    paths = make_fleet_certs(out_dir, hosts)
    for name, (cert, key) in paths.items():
        click.echo(f"{name:9s} {cert}  {key} (mode 600)")
    click.echo("ca-key.pem signs more certificates: keep it off the robots and the router")


from .bench import bench  # noqa: E402  the fleet benchmark lives with the other benchmarks


@bench.command("fleet")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="the robot description each simulated robot copies")
@click.option("--robots", type=int, default=8)
@click.option("--trials", type=int, default=5, help="fleet e-stops (each followed by a reset and a standup)")
@click.option("--seconds", type=float, default=10.0, help="record stream length for the CPU figure")
@click.option("--rate", "rate_hz", type=float, default=50.0, help="the simulated robots' loop rate")
@click.option("--junk-hz", type=float, default=1000.0, show_default=True,
              help="junk on the fleet key while one robot is e-stopped on its own key (0: skip that part)")
@click.option("--json", "as_json", is_flag=True)
def bench_fleet(config_path, robots, trials, seconds, rate_hz, junk_hz, as_json):
    """Fleet link CPU per robot per tick, and fleet e-stop latency p50/p99 across N simulated robots."""
    from ..bench import fleet as b
    from ..robot.config import default_config_path
    with _fleet_errors():
        r = b.run(config_path or default_config_path(), robots, trials, seconds, rate_hz, junk_hz)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))
