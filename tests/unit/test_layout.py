"""The shipped Foxglove layout is the one `fleet.observe.layout` builds, on the topics recordings hold."""

from __future__ import annotations

import json
from pathlib import Path

from fleet.observe.layout import layout_json
from fleet.observe.scene_foxglove import ERROR_TOPIC, SCENE_TOPIC

SHIPPED = Path(__file__).resolve().parents[2] / "configs" / "foxglove-layout.json"


def test_shipped_layout_is_current() -> None:
    assert SHIPPED.read_text() == layout_json(), (
        "regenerate: python -m fleet.observe.layout > configs/foxglove-layout.json"
    )


def test_layout_shows_the_scene_and_plots_the_error() -> None:
    layout = json.loads(SHIPPED.read_text())
    text = json.dumps(layout)
    assert '"panelType": "ThreeDee"' in text and '"panelType": "Plot"' in text
    three_d = layout["content"]["items"][0]["content"]
    assert three_d["config"]["topics"][SCENE_TOPIC]["visible"] is True
    assert f"{ERROR_TOPIC}.worst_m" in text
