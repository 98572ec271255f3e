"""The must-show fleet scenario: 8 simulated robots (`run --sim` processes, each its own name and config,
UDP teleop off, fleet on over loopback behind one zenoh router), commanded over the fleet.

Motion is judged from the servos' measured present positions (read over the simulated bus and published
in the decimated tick records), not from the command the daemon believes it follows.
"""

import json
import signal
import time

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("zenoh")

from conftest import CONFIG  # noqa: E402
from spiderbot_rt.bench.fleet import SimFleet, estop_and_wait, wait_states  # noqa: E402
from spiderbot_rt.cli import main  # noqa: E402
from spiderbot_rt.fleet import name_of  # noqa: E402
from spiderbot_rt.fleet.client import Commander, FleetView  # noqa: E402

pytestmark = pytest.mark.realtime   # 8 daemons, a zenoh router and this process, on the wall clock

N = 8
# 8 daemons on a 2-core CI machine: 25 Hz instead of 50 and a tolerant overrun limit, so that load does
# not fault the robots (the e-stop bound below then includes up to one 40 ms tick). `bench fleet` runs
# them at the shipped 50 Hz.
LIGHT = {"control": {"rate_hz": 25.0}, "safety": {"overrun_limit": None, "watchdog_periods": 25}}  # null: off
DEADMAN_S = 0.5   # the shipped safety.command_timeout_s


class Positions:
    """Every robot's measured joint positions from its tick records, with receive times."""

    def __init__(self, session):
        self.samples: dict[str, list[tuple[float, np.ndarray]]] = {}
        self.sub = session.declare_subscriber("spiderbot/*/tick", self._on)

    def _on(self, sample):
        rec = json.loads(sample.payload.to_bytes())
        if rec.get("position"):
            self.samples.setdefault(name_of(sample.key_expr), []).append(
                (time.monotonic(), np.array(rec["position"])))

    def motion(self, name: str, since: float) -> float:
        """Largest peak-to-peak joint excursion (rad) since ``since``."""
        p = [q for t, q in self.samples.get(name, []) if t >= since]
        return float(np.max(np.ptp(np.array(p), axis=0))) if len(p) > 2 else float("nan")


def _why(fleet, view, names) -> str:
    """Each robot's state, and the lines of its log that say why one is not up."""
    out = []
    for n in names:
        state = view.status.get(n, ({},))[0].get("state")
        out.append(f"{n}: {state} alive={n in view.alive}")
        if state not in ("RUNNING", "STAND"):
            out += [f"  {ln}" for ln in fleet.log(n).splitlines() if "->" in ln or "rror" in ln][-6:]
    return "\n".join(out)


def walk(cmd, robots, seconds, **fields):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        cmd.send(robots, mode="walk", **fields)
        time.sleep(0.04)


def test_eight_robots_status_commands_estop_and_liveliness(tmp_path):
    # a 2 s zenoh lease (default 10 s), through the robots' own zenoh config file
    lease = tmp_path / "zenoh.json5"
    lease.write_text("{transport: {link: {tx: {lease: 2000}}}}")
    light = {**LIGHT, "fleet": {"zenoh_config": str(lease)}}
    with SimFleet(N, CONFIG, str(tmp_path), duration=90, overrides=light) as fleet:
        s = fleet.session()
        try:
            view, pos = FleetView(s), Positions(s)
            cmd = Commander(s, fleet.key(), sender="test-operator")
            names = fleet.names
            assert wait_states(view, names, ("RUNNING", "STAND"), 60), _why(fleet, view, names)

            # all 8 in `fleet status`, as a user runs it
            r = CliRunner().invoke(main, ["fleet", "--mode", "client", "--connect", fleet.endpoint, "status",
                                          "--json", "--expect", str(N), "--wait", "10"])
            assert r.exit_code == 0, r.output
            rows = json.loads(r.output)
            assert sorted(row["robot"] for row in rows if row["alive"]) == sorted(names)
            assert all(row["rate_hz"] and row["battery_v"] for row in rows)
            r = CliRunner().invoke(main, ["fleet", "--mode", "client", "--connect", fleet.endpoint, "status"])
            table = r.output.splitlines()
            assert r.exit_code == 0 and table[0].split()[:3] == ["robot", "alive", "state"]
            assert sorted(line.split()[0] for line in table[1:]) == sorted(names)

            # everyone stands (the fixed fallback walks on the spot), then only r0 and r1 walk
            cmd.send(None, mode="stand")
            assert wait_states(view, names, ("STAND",), 10), {n: view.status[n][0] for n in names}
            t_walk = time.monotonic()
            walk(cmd, ["r0", "r1"], 3.0, vx=0.3)
            moving = {n: pos.motion(n, t_walk + 1.0) for n in names}
            for n in names:
                st = view.status[n][0]
                if n in ("r0", "r1"):
                    assert st["state"] == "RUNNING" and st["command"]["source"] == "fleet:bench/test-operator", st
                    assert moving[n] > 0.05, moving
                else:
                    assert st["state"] == "STAND", (n, st)
                    assert moving[n] < 0.01, moving

            # unsigned and replayed commands: no effect on a standing robot's servos
            time.sleep(1.0)  # r0/r1 go stale -> STAND (the deadman)
            assert wait_states(view, names, ("STAND",), 5)
            replay = cmd.payload("r2", mode="walk", vx=0.3)
            for_r1 = cmd.payload("r1", mode="walk", vx=0.3)   # signed for r1: r4 has not seen this seq
            s.put("spiderbot/r2/cmd", replay)          # accepted once: r2 starts walking ...
            unsigned = Commander(s, None, sender="intruder")
            t_bad = time.monotonic()
            for _ in range(40):
                s.put("spiderbot/r2/cmd", replay)      # ... a replay of the same bytes does not keep it going
                unsigned.send(["r3"], mode="walk", vx=0.3)
                s.put("spiderbot/r4/cmd", for_r1)      # another robot's command, replayed to r4
                time.sleep(0.04)
            time.sleep(1.0)
            for victim in ("r3", "r4"):
                assert view.status[victim][0]["state"] == "STAND"
                assert pos.motion(victim, t_bad) < 0.01, victim
            r4 = [a for _, a in view.acks if a["on"] == "spiderbot/r4/cmd"]
            assert r4 and not any(a["accepted"] for a in r4)
            # NACKed with the reason (at most 10 NACKs in any second per sender); the others are acked
            # pending / no_reply (acks that are not answers are limited to 10/s per key: no amplifier)
            reasons = [a["reason"] for a in r4]
            assert set(reasons) <= {"wrong_robot", "pending", "no_reply"} and 5 <= reasons.count("wrong_robot") <= 20, \
                reasons
            assert view.status["r2"][0]["state"] == "STAND"   # stood again: the replays were not fresh commands
            acks = [a for _, a in view.acks if a["on"] in ("spiderbot/r2/cmd", "spiderbot/r3/cmd")]
            assert sum(bool(a["accepted"]) for a in acks if a["robot"] == "r2") == 1, [a for a in acks if a["robot"] == "r2"][:6]
            assert not any(a["accepted"] for a in acks if a["robot"] == "r3")
            # the unsigned ones never left r3's link (refused before any queue), all counted there
            assert view.wait(lambda v: v.status["r3"][0]["link"]["keys"]["own"]["dropped"].get("unsigned") == 40, 3), \
                view.status["r3"][0]["link"]
            assert "bad_hmac" not in fleet.log("r3") and "Traceback" not in fleet.log("r3")

            # a fleet e-stop: every robot latches it, put -> the loop's ESTOP transition, both on
            # CLOCK_MONOTONIC (one machine); the robot reports it in its event. The bound is the deadman's
            # (command_timeout_s, 0.5 s): an e-stop lands before a lost link would have stopped the robot
            # anyway, and a robot that took it only at its next status, lease or retry round would miss
            # it. The latency figure is `bench fleet`'s (p50/p99 over trials, 50 Hz): on this test's
            # loaded 2-core machine (8 daemons at 25 Hz, two CPU hogs, load ~11) it measured 130-300 ms.
            latched = estop_and_wait(view, cmd, names, timeout=5.0)
            print("fleet e-stop ms (latched, event received here):",
                  sorted((round(a, 1), round(b, 1)) for a, b in latched.values()))
            assert set(latched) == set(names), latched
            assert all(0 < at < 1000 * DEADMAN_S for at, _ in latched.values()), latched
            walk(cmd, ["r0"], 0.5, vx=0.3)              # latched: a walk command does not release it
            assert wait_states(view, names, ("ESTOP",), 2)
            assert all(view.status[n][0]["torque_on"] is False for n in names)

            # a killed robot disappears at once (its TCP link closes) ...
            t_kill = time.monotonic()
            fleet.kill("r7")
            assert view.wait(lambda v: "r7" not in v.alive, 2)
            print(f"killed robot gone after {time.monotonic() - t_kill:.2f} s")
            # ... and a frozen one (a dead host: no FIN) within the liveliness timeout, the 2 s lease
            t_stop = time.monotonic()
            fleet.robots["r6"].send_signal(signal.SIGSTOP)
            try:
                assert view.wait(lambda v: "r6" not in v.alive, 2.0 + 1.5)
                print(f"frozen robot gone after {time.monotonic() - t_stop:.2f} s")
            finally:
                fleet.robots["r6"].send_signal(signal.SIGCONT)
            r = CliRunner().invoke(main, ["fleet", "--mode", "client", "--connect", fleet.endpoint, "status",
                                          "--json", "--wait", "0.5"])
            alive = {row["robot"] for row in json.loads(r.output) if row["alive"]}
            assert "r7" not in alive and set(names) - {"r6", "r7"} <= alive
            view.close()
        finally:
            s.close()
