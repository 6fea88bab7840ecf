"""The Foxglove layout shipped as `configs/foxglove-layout.json`, built with foxglove-sdk's layouts.

A 3D panel on `/scene` seen from above in frame `world`, a plot of `/formation_error` (worst,
mean and per-level worst for up to three levels) and the latest error message. The same topics
come from a recording and from `fleet view`, so the layout serves both.
Regenerate with `python -m fleet.observe.layout > configs/foxglove-layout.json`.
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from fleet.observe.scene_foxglove import ERROR_TOPIC, SCENE_TOPIC, WORLD_FRAME

LEVELS_PLOTTED = 3


def fleet_layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(
        title="fleet",
        config=fl.ThreeDeeConfig(
            follow_tf=WORLD_FRAME,
            topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},  # `/tf` is read by itself
            layers={"grid": fl.BaseRendererGridLayerSettings(frame_id=WORLD_FRAME, size=60.0, divisions=30.0)},
            camera_state=fl.ThreeDeeCameraState(distance=45.0, perspective=False, phi=0.0, target=(0.0, 0.0, 0.0)),
        ),
    )
    series = [
        fl.PlotSeries(value=f"{ERROR_TOPIC}.worst_m", label="worst robot [m]"),
        fl.PlotSeries(value=f"{ERROR_TOPIC}.mean_m", label="mean [m]"),
    ] + [
        fl.PlotSeries(value=f"{ERROR_TOPIC}.levels_m[{k}]", label=f"level {k + 1} worst [m]")
        for k in range(LEVELS_PLOTTED)
    ]
    plot = fl.PlotPanel(title="formation error", config=fl.PlotConfig(paths=series, show_legend=True, min_y_value=0.0))
    raw = fl.RawMessagesPanel(title="latest error", config=fl.RawMessagesConfig(topic_path=ERROR_TOPIC))
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=2, content=three_d),
                fl.SplitItem(
                    proportion=1,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[fl.SplitItem(proportion=2, content=plot), fl.SplitItem(proportion=1, content=raw)],
                    ),
                ),
            ],
        )
    )


def layout_json() -> str:
    """The layout as the indented JSON file shipped in configs/."""
    return json.dumps(json.loads(fleet_layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
