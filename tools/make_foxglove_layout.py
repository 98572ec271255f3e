"""Writes spiderbot_rt/data/foxglove_layout.json, the Foxglove layout shipped with the project, with
foxglove-sdk's layout builder (foxglove.layouts). Run after changing channels: python tools/make_foxglove_layout.py
"""

from __future__ import annotations

import json
import os

import foxglove.layouts as fl

from spiderbot_rt.robot.geometry import JOINT_NAMES

OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "spiderbot_rt", "data",
                   "foxglove_layout.json")


def joint_plot(part: str) -> fl.PlotPanel:
    """Joint positions by name (a message-path filter on foxglove.JointStates), one series per leg."""
    return fl.PlotPanel(config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f'/joint_states.joints[:]{{name=="{n}"}}.position', label=n)
               for n in JOINT_NAMES if n.endswith(part)],
        y_axis_label="rad", show_legend=True, following_view_width=10))


def plot(paths: dict[str, str], unit: str) -> fl.PlotPanel:
    return fl.PlotPanel(config=fl.PlotConfig(paths=[fl.PlotSeries(value=v, label=k) for k, v in paths.items()],
                                             y_axis_label=unit, show_legend=True, following_view_width=30))


def layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(config=fl.ThreeDeeConfig(
        follow_tf="base", fixed_frame="world", follow_mode="follow-position",
        layers={"robot": fl.BaseRendererUrdfLayerSettings(source_type="topic", topic="/robot_description",
                                                          control_mode="transforms")},
        topics={"/markers": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    state = fl.StateTransitionsPanel(config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/timing.state", label="state"),
        fl.StateTransitionsSeries(value="/command.mode", label="command mode"),
        fl.StateTransitionsSeries(value="/command.fresh", label="command fresh")]))
    teleop = plot({"vx": "/command.vx", "vy": "/command.vy", "wz": "/command.wz"}, "m/s, rad/s")
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=3, content=three_d),
            fl.SplitItem(proportion=1, content=state)])),
        fl.SplitItem(proportion=2, content=fl.TabContainer(tabs=[
            fl.TabItem(title="joints", content=fl.SplitContainer(direction="column", items=[
                fl.SplitItem(proportion=1, content=joint_plot("_femur")),
                fl.SplitItem(proportion=1, content=joint_plot("_coxa"))])),
            fl.TabItem(title="timing, battery, teleop", content=fl.SplitContainer(direction="column", items=[
                fl.SplitItem(proportion=1, content=plot({"lateness": "/timing.lateness_ms"}, "ms")),
                fl.SplitItem(proportion=1, content=plot({"battery": "/timing.battery_v"}, "V")),
                fl.SplitItem(proportion=1, content=teleop)])),
        ])),
    ]))


if __name__ == "__main__":
    text = json.dumps(json.loads(layout().to_json()), indent=1) + "\n"
    with open(OUT, "w") as f:
        f.write(text)
    print(OUT)
