"""``replay plot``: PNGs of a session (matplotlib is an optional extra: pip install 'spiderbot_rt[plots]').

- command.png: commanded vx, vy, wz next to the achieved proxies the robot measures: yaw rate (gyro z)
  against wz, and the coxa swing speed (mean |coxa velocity|) against |vx|, |vy|.
- joints.png: target vs measured position for every joint.
- lateness.png: histogram of tick lateness.
- battery.png: the lowest servo input voltage over time.
"""

from __future__ import annotations

import os

import numpy as np

from .replay import iter_json


def _series(path: str):
    data = {"cmd": [], "imu": [], "js": [], "tg": [], "late": [], "bat": []}
    names = None
    t0 = None
    for topic, t, m in iter_json(path, ["/command", "/imu", "/joint_states", "/targets", "/timing",
                                        "/servo_health"]):
        t0 = t if t0 is None else t0
        ts = (t - t0) / 1e9
        if topic == "/command":
            data["cmd"].append((ts, m["vx"], m["vy"], m["wz"]))
        elif topic == "/imu":
            data["imu"].append((ts, *m["gyro"]))
        elif topic == "/joint_states":
            names = m["name"]
            data["js"].append((ts, m["position"], m["velocity"]))
        elif topic == "/targets":
            data["tg"].append((ts, m["position"]))
        elif topic == "/timing":
            data["late"].append(m["lateness_ms"])
        elif topic == "/servo_health":
            volts = [j["voltage"] for j in m["joints"].values() if j.get("voltage")]
            if volts:
                data["bat"].append((ts, min(volts)))
    return data, names or []


def plot(path: str, out_dir: str) -> list[str]:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("replay plot needs matplotlib: pip install 'spiderbot_rt[plots]'") from None
    os.makedirs(out_dir, exist_ok=True)
    data, names = _series(path)
    files = []

    def save(fig, name):
        f = os.path.join(out_dir, name)
        fig.tight_layout()
        fig.savefig(f, dpi=90)
        plt.close(fig)
        files.append(f)

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    if data["cmd"]:
        c = np.array(data["cmd"])
        axes[0].plot(c[:, 0], c[:, 1], label="vx cmd (m/s)")
        axes[1].plot(c[:, 0], c[:, 2], label="vy cmd (m/s)")
        axes[2].plot(c[:, 0], c[:, 3], label="wz cmd (rad/s)")
    if data["imu"]:
        g = np.array(data["imu"])
        axes[2].plot(g[:, 0], g[:, 3], label="yaw rate, gyro z (rad/s)", alpha=0.7)
    if data["js"] and names:
        t = np.array([x[0] for x in data["js"]])
        vel = np.array([x[2] for x in data["js"]])
        coxa = [i for i, n in enumerate(names) if n.endswith("coxa")]
        swing = np.abs(vel[:, coxa]).mean(axis=1)
        axes[0].plot(t, swing, label="mean |coxa velocity| (rad/s), stepping proxy", alpha=0.7)
    for ax in axes:
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("commanded vs achieved (proxies)")
    save(fig, "command.png")

    if data["js"] and data["tg"]:
        n = len(names)
        cols = 4
        rows = (n + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(14, 2.2 * rows), sharex=True)
        tj = np.array([x[0] for x in data["js"]])
        pj = np.array([x[1] for x in data["js"]])
        tt = np.array([x[0] for x in data["tg"]])
        pt = np.array([x[1] for x in data["tg"]])
        for i, ax in enumerate(np.array(axes).reshape(-1)):
            if i >= n:
                ax.axis("off")
                continue
            ax.plot(tt, pt[:, i], label="target", lw=1)
            ax.plot(tj, pj[:, i], label="measured", lw=1, alpha=0.8)
            ax.set_title(names[i], fontsize=9)
            ax.grid(alpha=0.3)
        axes.reshape(-1)[0].legend(fontsize=7)
        fig.suptitle("joint targets vs positions (rad)")
        save(fig, "joints.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    if data["late"]:
        ax.hist(data["late"], bins=60)
    ax.set_xlabel("lateness (ms)")
    ax.set_ylabel("ticks")
    ax.set_title("tick lateness")
    save(fig, "lateness.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    if data["bat"]:
        b = np.array(data["bat"])
        ax.plot(b[:, 0], b[:, 1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("V")
    ax.set_title("battery (lowest servo input voltage)")
    ax.grid(alpha=0.3)
    save(fig, "battery.png")
    return files
