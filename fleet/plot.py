"""`fleet plot`: a picture of a recorded run (trajectories, slots, links, formation error)."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from numpy.typing import NDArray

from fleet.formation.hierarchy import Label

Array = NDArray[np.float64]


@dataclass
class Run:
    """What a recording holds, per robot label: poses (t, x, y, θ) and slots (t, x, y)."""

    poses: dict[Label, Array] = field(default_factory=dict)
    slots: dict[Label, Array] = field(default_factory=dict)
    commands: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    t0_s: float | None = None

    def error_series(self, label: Label) -> tuple[Array, Array]:
        """Distance from slot against time, on the slot's timestamps."""
        pose, slot = self.poses[label], self.slots[label]
        x = np.interp(slot[:, 0], pose[:, 0], pose[:, 1])
        y = np.interp(slot[:, 0], pose[:, 0], pose[:, 2])
        return slot[:, 0], np.hypot(x - slot[:, 1], y - slot[:, 2])


def load_run(path: str | Path) -> Run:
    poses: dict[Label, list[tuple[float, ...]]] = defaultdict(list)
    slots: dict[Label, list[tuple[float, ...]]] = defaultdict(list)
    run = Run()
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            parts = channel.topic.split("/")
            if len(parts) < 3:
                continue
            data = json.loads(message.data)
            kind = parts[2]
            if kind == "pose":
                poses[Label.parse("/".join(parts[3:6]))].append((data["t"], data["x"], data["y"], data["theta"]))
            elif kind == "reference":
                slots[Label.parse("/".join(parts[3:6]))].append((data["t"], data["x"], data["y"]))
            elif kind == "formation":
                run.commands.append((int(parts[3]), data))
            elif kind == "mission":
                run.t0_s = data["t0"]
    run.poses = {label: np.array(rows) for label, rows in poses.items()}
    run.slots = {label: np.array(rows) for label, rows in slots.items()}
    return run


def plot_run(run: Run, output: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not run.poses:
        raise ValueError("the recording holds no poses")
    t0 = run.t0_s if run.t0_s is not None else min(p[0, 0] for p in run.poses.values())
    fig, (ax_xy, ax_err) = plt.subplots(1, 2, figsize=(14, 6.5), gridspec_kw={"width_ratios": [1.2, 1]})
    levels = sorted({label.level for label in run.poses})
    colours = {level: plt.get_cmap("tab10")(k) for k, level in enumerate(levels)}
    for label, pose in sorted(run.poses.items(), key=lambda item: (item[0].level, item[0].i, item[0].j)):
        ax_xy.plot(pose[:, 1], pose[:, 2], color=colours[label.level], lw=1.2)
        if label in run.slots:
            slot = run.slots[label]
            ax_xy.plot(slot[:, 1], slot[:, 2], color=colours[label.level], lw=0.8, ls="--", alpha=0.6)
    # The hierarchy's links at a few instants.
    ends = [p[-1, 0] for p in run.poses.values()]
    roots = _group_roots(list(run.poses))
    for fraction in (0.0, 0.33, 0.66, 1.0):
        instant = t0 + fraction * (min(ends) - t0)
        points = {label: (np.interp(instant, p[:, 0], p[:, 1]), np.interp(instant, p[:, 0], p[:, 2])) for label, p in run.poses.items()}
        for label, (x, y) in points.items():
            ax_xy.plot(x, y, "o", color=colours[label.level], ms=4)
            if label in roots:
                px, py = points[roots[label]]
                ax_xy.plot([px, x], [py, y], color="0.4", lw=0.6)
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x east [m]")
    ax_xy.set_ylabel("y north [m]")
    ax_xy.set_title(title or "trajectories (solid) and slots (dashed)")
    for level in levels:
        series = [run.error_series(label) for label in run.poses if label.level == level and label in run.slots]
        if not series:
            continue
        t = series[0][0]
        worst = np.max([np.interp(t, s_t, s_e) for s_t, s_e in series], axis=0)
        ax_err.plot(t - t0, worst, color=colours[level], label=f"level {level} (worst robot)")
    for level, command in run.commands:
        ax_err.axvspan(command["start"] - t0, command["start"] + command["duration"] - t0, color="0.85", alpha=0.5)
        ax_err.annotate(f"L{level}", (command["start"] - t0, 0), fontsize=8)
    ax_err.set_yscale("symlog", linthresh=0.01)
    ax_err.set_xlabel("time since start [s]")
    ax_err.set_ylabel("distance from slot [m]")
    ax_err.set_title("formation error per level (grey: formation changes)")
    ax_err.legend()
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=110)
    plt.close(fig)
    return output


def _group_roots(labels: list[Label]) -> dict[Label, Label]:
    """Each label's group root (the label's i is its breadth-first number; the leader for level 1).

    Sorting labels by (level, i, j) reproduces the breadth-first numbering when every robot is
    present, which a recording of a whole fleet has.
    """
    by_number = dict(enumerate(sorted(labels, key=lambda lab: (lab.level, lab.i, lab.j))))
    return {label: by_number[label.i] for label in labels if label.level > 0 and label.i in by_number}
