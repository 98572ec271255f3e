"""``replay plot``: PNGs of a session (matplotlib is an optional extra: pip install 'spiderbot_rt[plots]').

Every time axis is seconds since the first tick, shaded by the supervisor's state (RUNNING green, STANDUP
blue, FAULT red, ESTOP orange, the rest grey), so a 2-minute run reads at a glance:

- command.png: commanded vx and vy (m/s) with the stepping proxy (mean |coxa velocity|, rad/s) on its own
  right-hand axis; commanded wz against the measured yaw rate (gyro z), both rad/s.
- joints.png: per joint, target and measured position (rad) with the joint limits, and the tracking error
  (target - measured, RMS over one second, rad) on a right-hand axis.
- lateness.png: tick lateness and tick work (ms) over time against the tick budget (1/rate), and the
  lateness histogram.
- battery.png: the lowest servo input voltage (V) with the safety cutoff; current (A) and power (W) where
  the log has a current.

Every fault (``logs.faults``: each latched cause) is a red vertical line at its tick on every time axis,
labelled with its kind, joint, value and threshold on the top axes; in joints.png the joint it names is
drawn thick in red with a red frame and its title says the fault, and a suptitle lists the faults.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import SpiderbotError
from .faults import event as fault_event
from .faults import is_latching, safety_config
from .replay import LogError, iter_json, joint_states, metadata

STATE_COLORS = {"RUNNING": "#2ca02c", "STANDUP": "#9467bd", "STAND": "#1f77b4", "FAULT": "#d62728",
                "ESTOP": "#ff7f0e"}
OTHER_STATE = "#7f7f7f"


def _series(path: str) -> dict:
    d = {"cmd": [], "imu": [], "js": [], "tg": [], "timing": [], "bat": [], "names": None, "faults": []}
    t0 = None
    for topic, t, m in iter_json(path, ["/command", "/imu", "/joint_states", "/targets", "/timing",
                                        "/servo_health", "/state"]):
        t0 = t if t0 is None else t0
        ts = (t - t0) / 1e9
        if topic == "/state":
            if is_latching(m):
                d["faults"].append((ts, m))
        elif topic == "/command":
            d["cmd"].append((ts, m["vx"], m["vy"], m["wz"]))
        elif topic == "/imu" and m.get("gyro"):
            d["imu"].append((ts, *m["gyro"]))
        elif topic == "/joint_states":
            names, pos, vel, _ = joint_states(m)
            d["names"] = d["names"] or names
            d["js"].append((ts, [np.nan if x is None else x for x in pos],
                            [np.nan if x is None else x for x in vel]))
        elif topic == "/targets" and m.get("position") is not None:
            d["tg"].append((ts, m["position"]))
        elif topic == "/timing":
            if "tick" in m and "actual_ns" in m:
                # where a tick started, on this plot's axis: the first record's time plus the ticks' own clock
                # (a record is logged as its tick ends, which for a tick that turns torque off is ms later)
                if "first" not in d:
                    d["first"] = (ts, int(m["actual_ns"]))
                d.setdefault("tick_t", {})[int(m["tick"])] = d["first"][0] + (int(m["actual_ns"]) - d["first"][1]) / 1e9
            work = sum(v for k, v in (m.get("phases_ms") or {}).items() if k != "sensors")
            d["timing"].append((ts, m.get("lateness_ms") or 0.0, work, m.get("state", "")))
        elif topic == "/servo_health":
            joints = m.get("joints", {})
            volts = [j["voltage"] for j in joints.values() if j.get("voltage")]
            currents = [j["current"] for j in joints.values() if j.get("current") is not None]
            v = min(volts) if volts else m.get("battery_v")
            if v:
                d["bat"].append((ts, v, sum(currents) if currents else np.nan))
    if not d["timing"]:
        raise LogError(f"{path}: no /timing messages: nothing to plot")
    return d


def _limits(path: str, names: list[str]) -> tuple[dict[str, tuple[float, float]], float, float]:
    """Joint limits, battery cutoff and rate from the config the run logged."""
    import yaml
    # libyaml's parser where the wheel has it (same result, a fraction of the CPU: plots and info parse it)
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        logged = yaml.load(metadata(path).get("config", {}).get("yaml", ""), Loader=loader) or {}
    except yaml.YAMLError:
        logged = {}
    joints = logged.get("joints", {}) if isinstance(logged, dict) else {}
    limits = {n: tuple(joints[n]["limits"]) for n in names if isinstance(joints.get(n), dict) and
              joints[n].get("limits")}
    safety = logged.get("safety", {}) if isinstance(logged, dict) else {}
    control = logged.get("control", {}) if isinstance(logged, dict) else {}
    return limits, float(safety.get("battery_cutoff_v", 6.6)), float(control.get("rate_hz", 50.0))


def _state_spans(timing) -> list[tuple[float, float, str]]:
    spans = []
    for ts, _, _, state in timing:
        if spans and spans[-1][2] == state:
            spans[-1][1] = ts
        else:
            spans.append([ts, ts, state])
    return [(a, b, s) for a, b, s in spans]


def _shade(ax, spans) -> None:
    for a, b, s in spans:
        ax.axvspan(a, max(b, a + 0.02), color=STATE_COLORS.get(s, OTHER_STATE), alpha=0.12, lw=0)


FAULT_COLOR = "#d62728"


def _state_legend(fig, spans, faults=()) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    seen = list(dict.fromkeys(s for _, _, s in spans))
    handles = [Patch(color=STATE_COLORS.get(s, OTHER_STATE), alpha=0.3, label=s) for s in seen]
    if faults:
        handles.append(Line2D([], [], color=FAULT_COLOR, lw=1.5, label="fault (its tick)"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)


def _fault_label(e, who: bool = True) -> str:
    """``jam ML_femur: moved 0.08 rad of a 0.34 rad sweep, limit 0.09 rad`` (the config key left out)."""
    name = (e.joint or (f"bus {e.bus}" if e.bus else "")) if who else ""
    head = e.kind + (f" {name}" if name else "")
    if not e.value:
        return head
    return f"{head}: {e.value}" + (f", limit {e.threshold.split(' (')[0]}" if e.threshold else "")


def _mark_faults(ax, faults, label: bool = False, t_end: float | None = None, only=None, who: bool = True) -> None:
    """A vertical line at each fault's time (dashed and fainter for the faults ``only`` leaves out); with
    ``label``, each line's label at the top of the axes, on the side with room (``t_end``: the axis's end)."""
    for ts, e in faults:
        mine = only is None or only(e)
        ax.axvline(ts, color=FAULT_COLOR, lw=1.5 if mine else 0.8, ls="-" if mine else "--",
                   alpha=0.9 if mine else 0.5, zorder=5)
        if label and mine:
            right = t_end is not None and ts > 0.6 * t_end  # late in the run: the label to the line's left
            text = _fault_label(e, who) if who else _fault_label(e, who).replace(", limit", "\nlimit")
            ax.annotate(text, xy=(ts, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(-4 if right else 4, -4), textcoords="offset points", va="top",
                        ha="right" if right else "left", fontsize=7, color=FAULT_COLOR,
                        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": FAULT_COLOR, "alpha": 0.85},
                        zorder=6)


def _faults_title(faults) -> str:
    if not faults:
        return ""
    shown = "; ".join(f"{_fault_label(e)} at {ts:.2f} s" for ts, e in faults[:3])
    return f"\nFAULT: {shown}" + (f" (+{len(faults) - 3} more)" if len(faults) > 3 else "")


def figures(path: str) -> dict:
    """name -> matplotlib Figure (not saved); ``plot`` saves them."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SpiderbotError("replay plot needs matplotlib: pip install 'spiderbot_rt[plots]'") from None
    d = _series(path)
    names = d["names"] or []
    limits, cutoff, rate = _limits(path, names)
    spans = _state_spans(d["timing"])
    safety = safety_config(metadata(path))
    # at its tick's start, as replay info gives it (the /state record is logged when the tick ends)
    tick_t = d.get("tick_t", {})
    faults = [(t, fault_event(m, round(t, 3), safety)) for ts, m in d["faults"]
              for t in [tick_t.get(int(m.get("tick", -1)), ts)]]
    faulted = {e.joint for _, e in faults if e.joint}
    t_end = d["timing"][-1][0]
    figs = {}

    # -- command vs achieved ------------------------------------------------------------------------------
    fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    if d["cmd"]:
        c = np.array(d["cmd"])
        axes[0].plot(c[:, 0], c[:, 1], label="vx commanded", color="C0")
        axes[1].plot(c[:, 0], c[:, 2], label="vy commanded", color="C0")
        axes[2].plot(c[:, 0], c[:, 3], label="wz commanded", color="C0")
    if d["imu"]:
        g = np.array(d["imu"])
        axes[2].plot(g[:, 0], g[:, 3], label="yaw rate measured (gyro z)", color="C1", alpha=0.6, lw=0.8)
    axes[0].set_ylabel("vx (m/s)")
    axes[1].set_ylabel("vy (m/s)")
    axes[2].set_ylabel("wz, yaw rate (rad/s)")
    if d["js"] and names:
        t = np.array([x[0] for x in d["js"]])
        vel = np.array([x[2] for x in d["js"]], dtype=float)
        coxa = [i for i, n in enumerate(names) if n.endswith("coxa")]
        swing = np.nanmean(np.abs(vel[:, coxa]), axis=1)
        k = max(1, int(rate / 2))  # half-second mean: the stepping envelope, not each step
        swing = np.convolve(swing, np.ones(k) / k, mode="same")
        ax2 = axes[0].twinx()
        ax2.plot(t, swing, color="C2", alpha=0.7, lw=0.8, label="stepping proxy: mean |coxa velocity|")
        ax2.set_ylabel("mean |coxa vel| (rad/s)", color="C2")
        ax2.legend(loc="upper left", fontsize=8)
    for k, ax in enumerate(axes):
        _shade(ax, spans)
        _mark_faults(ax, faults, label=k == 0, t_end=t_end)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time since first tick (s)")
    fig.suptitle("commanded vs achieved" + _faults_title(faults))
    _state_legend(fig, spans, faults)
    figs["command.png"] = fig

    # -- joints: tracking and limits ------------------------------------------------------------------------
    if d["js"] and names:
        n = len(names)
        cols = 3
        rows = (n + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(15, 2.4 * rows), sharex=True)
        tj = np.array([x[0] for x in d["js"]])
        pj = np.array([x[1] for x in d["js"]], dtype=float)
        has_tg = bool(d["tg"])
        if has_tg:
            tt = np.array([x[0] for x in d["tg"]])
            pt = np.array([[np.nan if v is None else v for v in x[1]] for x in d["tg"]], dtype=float)
        for i, ax in enumerate(np.array(axes).reshape(-1)):
            if i >= n:
                ax.axis("off")
                continue
            name = names[i]
            hit = name in faulted
            _shade(ax, spans)
            # every fault's moment on every joint; the joint a fault names gets it solid and labelled
            _mark_faults(ax, faults, label=hit, t_end=t_end, who=False,
                         only=lambda e, name=name: e.joint in (None, name))
            if has_tg:
                ax.plot(tt, pt[:, i], label="target", lw=0.8, color="C0")
            # the joint a fault names: its measured trace thick and red, its frame red
            ax.plot(tj, pj[:, i], label="measured", lw=2.0 if hit else 0.8, alpha=0.9 if hit else 0.8,
                    color=FAULT_COLOR if hit else "C1")
            if hit:
                for sp in ax.spines.values():
                    sp.set_edgecolor(FAULT_COLOR)
                    sp.set_linewidth(2.0)
            if name in limits:
                for v in limits[name]:
                    ax.axhline(v, color="k", ls="--", lw=0.8, label="limit" if v == limits[name][0] else None)
            if has_tg:
                err = np.interp(tj, tt, pt[:, i]) - pj[:, i]
                k = max(1, int(rate))  # RMS over one second: readable over minutes, still shows each phase
                rms = np.sqrt(np.convolve(np.nan_to_num(err) ** 2, np.ones(k) / k, mode="same"))
                ax2 = ax.twinx()
                ax2.plot(tj, rms, color="C5", lw=1.0, label="tracking error (1 s RMS)")
                ax2.set_ylim(bottom=0)
                ax2.set_ylabel("|error| (rad)", fontsize=7, color="C5")
                ax2.tick_params(labelsize=7)
            if hit:
                kinds = ", ".join(dict.fromkeys(e.kind for _, e in faults if e.joint == name))
                ax.set_title(f"{name}: FAULT ({kinds})", fontsize=9, color=FAULT_COLOR, fontweight="bold")
            else:
                ax.set_title(name, fontsize=9)
            ax.set_ylabel("position (rad)", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        for ax in np.array(axes).reshape(-1)[-cols:]:
            ax.set_xlabel("time since first tick (s)", fontsize=8)
        np.array(axes).reshape(-1)[0].legend(fontsize=7, loc="upper left")
        fig.suptitle("joint targets vs measured positions, limits (dashed), tracking error 1 s RMS (brown, right axis)"
                     + _faults_title(faults))
        _state_legend(fig, spans, faults)
        figs["joints.png"] = fig

    # -- timing against the budget ---------------------------------------------------------------------------
    budget = 1000.0 / rate
    tm = np.array([(x[0], x[1], x[2]) for x in d["timing"]])
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(14, 4), gridspec_kw={"width_ratios": [3, 1]})
    _shade(ax, spans)
    _mark_faults(ax, faults, label=True, t_end=t_end)
    ax.plot(tm[:, 0], tm[:, 2], lw=0.6, label="tick work", color="C0")
    ax.plot(tm[:, 0], tm[:, 1], lw=0.6, label="lateness (start after deadline)", color="C1")
    ax.axhline(budget, color="C3", ls="--", label=f"budget {budget:.0f} ms (1/{rate:.0f} Hz)")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("time since first tick (s)")
    ax.set_ylabel("ms")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    axh.hist(tm[:, 1], bins=60, color="C1")
    axh.set_xlabel("lateness (ms)")
    axh.set_ylabel("ticks")
    fig.suptitle(f"tick timing: {len(tm)} ticks, lateness p99 {np.percentile(tm[:, 1], 99):.3f} ms"
                 + _faults_title(faults))
    _state_legend(fig, spans, faults)
    figs["lateness.png"] = fig

    # -- battery -----------------------------------------------------------------------------------------------
    fig, ax = plt.subplots(figsize=(12, 4))
    _shade(ax, spans)
    _mark_faults(ax, faults, label=True, t_end=t_end)
    if d["bat"]:
        b = np.array(d["bat"], dtype=float)
        ax.plot(b[:, 0], b[:, 1], label="lowest servo input voltage", color="C0")
        if np.isfinite(b[:, 2]).any():
            ax2 = ax.twinx()
            ax2.plot(b[:, 0], b[:, 2], color="C1", lw=0.8, label="current (A)")
            ax2.plot(b[:, 0], b[:, 2] * b[:, 1], color="C2", lw=0.8, label="power (W)")
            ax2.set_ylabel("current (A) / power (W)")
            ax2.legend(loc="lower right", fontsize=8)
        else:
            ax.text(0.01, 0.92, "current and power: not in this log", transform=ax.transAxes, fontsize=8)
    ax.axhline(cutoff, color="C3", ls="--", label=f"cutoff {cutoff:.1f} V")
    ax.set_xlabel("time since first tick (s)")
    ax.set_ylabel("voltage (V)")
    ax.set_title("battery" + _faults_title(faults))
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    _state_legend(fig, spans, faults)
    figs["battery.png"] = fig
    return figs


def plot(path: str, out_dir: str) -> list[str]:
    figs = figures(path)
    import matplotlib.pyplot as plt
    os.makedirs(out_dir, exist_ok=True)
    files = []
    for name, fig in figs.items():
        f = os.path.join(out_dir, name)
        fig.tight_layout(rect=(0, 0.04, 1, 1))
        fig.savefig(f, dpi=90)
        plt.close(fig)
        files.append(f)
    return files
