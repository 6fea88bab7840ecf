"""The fleet's state as ROS 2 messages, every period: the part the gateway and the rosbag2 recorder share.

Each robot's newest pose (as PoseStamped and Odometry), its newest reference, the /tf of the poses
that moved, and once a second /diagnostics, handed to one `Sink` per topic: a zenoh publisher in
the gateway, a bag connection in the recorder. A message goes out once, stamped with its own time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

from fleet.config import FleetConfig
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, Reference
from fleet.core.hierarchy import Label
from fleet.ros2.convert import RobotHealth, diagnostic_array, gateway_status, odometry, pose_stamped, tf_message
from fleet.ros2.fleet_view import POSE_STALE_S, FleetView
from fleet.ros2.messages import Ros2Types
from fleet.ros2.topics import DIAGNOSTICS, ROBOT_TOPICS, TF, Topic, robot_topic
from fleet.runtime.zenoh_session import host_groups

DIAGNOSTICS_PERIOD_S = 1.0
"""diagnostic_updater's default period."""


class Sink(Protocol):
    def put(self, message: Any) -> None: ...


class Republisher:
    """Turns a `FleetView` into messages on the sinks `make_sink` gives for each topic."""

    def __init__(
        self,
        config: FleetConfig,
        types: Ros2Types,
        clock: Callable[[], float],
        make_sink: Callable[[Topic], Sink],
        name: str,
    ) -> None:
        self.config = config
        self.types = types
        self.clock = clock
        self.name = name
        """Who speaks on /diagnostics besides the robots: `<fleet>/<name>`."""
        self.labels = config.robot_labels()
        self.view = FleetView(Keys(config.fleet.name), self.labels, host_groups(config))
        self.sinks = {
            (label, kind): make_sink(robot_topic(label, kind)) for label in self.labels for kind in ROBOT_TOPICS
        }
        self.tf = make_sink(TF)
        self.diagnostics = make_sink(DIAGNOSTICS)
        self._sent_t: dict[tuple[Label, str], float] = {}
        self.published = 0

    def _new(self, label: Label, kind: str, message: Pose | Reference, now_s: float) -> bool:
        """Whether `message` is newer than what went out for (label, kind), and not too old to show."""
        if self._sent_t.get((label, kind), 0.0) >= message.t or now_s - message.t > POSE_STALE_S:
            return False
        self._sent_t[(label, kind)] = message.t
        return True

    def publish_state(self) -> int:
        """Every robot's newest pose, odometry and reference, and the /tf of the poses; how many went."""
        self.view.update(time.monotonic())
        now_s, types, sent = self.clock(), self.types, 0
        moved: dict[Label, Pose] = {}
        for label in self.labels:
            pose = self.view.poses.get(label)
            if pose is not None and self._new(label, "pose", pose, now_s):
                self.sinks[(label, "pose")].put(pose_stamped(types, pose))
                self.sinks[(label, "odom")].put(odometry(types, label, pose))
                moved[label] = pose
                sent += 2
            reference = self.view.references.get(label)
            if reference is not None and self._new(label, "reference", reference, now_s):
                self.sinks[(label, "reference")].put(pose_stamped(types, reference))
                sent += 1
        if moved:
            self.tf.put(tf_message(types, moved))
            sent += 1
        self.published += sent
        return sent

    def publish_diagnostics(self, counts: dict[str, int] | None = None) -> None:
        """One status per robot, and this one's own with `counts` (what it took and refused)."""
        now, view = time.monotonic(), self.view
        robots = {
            label: RobotHealth(view.statuses.get(label), view.loop_rate_hz(label), view.status_stale(label, now))
            for label in self.labels
        }
        own_counts = {f"refused {reason}": n for reason, n in view.refused.items()}
        own_counts.update(counts or {})
        own_counts["messages published"] = self.published
        own = gateway_status(self.types, f"{self.config.fleet.name}/{self.name}", own_counts)
        self.diagnostics.put(diagnostic_array(self.types, self.clock(), self.config.fleet.name, robots, [own]))
