"""A `Scene` as Foxglove's well-known messages, for the recorder and the live view alike.

Topics (fixed, so one layout serves every fleet):
- `/scene`            foxglove.SceneUpdate: robots as arrows coloured per level, slots as
                      translucent discs, the hierarchy's links as one line list parent → child
- `/tf`               foxglove.FrameTransforms: frame `world` (ENU) → `robot/L/I/J` per robot
- `/formation_error`  JSON `FormationError`: worst and mean distance from slot, worst per level
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CylinderPrimitive,
    Duration,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from fleet.observe.scene import SLOT_ALPHA, Colour, FormationError, Mark, Scene, level_colour

SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
ERROR_TOPIC = "/formation_error"
WORLD_FRAME = "world"

ROBOT_LENGTH_M = 0.8
SLOT_DIAMETER_M = 0.6
LINK_COLOUR: Colour = (0.35, 0.35, 0.35, 0.9)
LIFETIME_S = 1.0
"""Entities not refreshed for this long vanish: a robot that has gone leaves the picture."""
SEPARATION_ALPHA = 0.15
OBSTACLE_COLOUR: Colour = (0.45, 0.45, 0.45, 0.8)
PLANNED_COLOUR: Colour = (0.1, 0.6, 0.9, 0.5)
"""The slots where the planner's latest transition ends."""


def robot_frame(mark: Mark) -> str:
    return f"robot/{mark.label.key()}"


@dataclass(frozen=True)
class SchemaRecord:
    """What an MCAP schema record needs: name, encoding and the schema bytes."""

    name: str
    encoding: str
    data: bytes
    message_encoding: str


def schema_record(message_type: Any) -> SchemaRecord:
    """The MCAP schema of a foxglove-sdk message class (protobuf descriptor set)."""
    schema = message_type.get_schema()
    return SchemaRecord(schema.name, schema.encoding, bytes(schema.data), "protobuf")


def _colour(rgba: Colour) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


@functools.cache
def _level_colour(level: int, alpha: float = 1.0) -> Color:
    """A level's colour, made once: a scene of 1000 robots asks for it thousands of times (the SDK copies it)."""
    return _colour(level_colour(level, alpha))


def _yaw(theta_rad: float) -> Quaternion:
    half = 0.5 * theta_rad
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def _pose(x_m: float, y_m: float, theta_rad: float, z_m: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x_m, y=y_m, z=z_m), orientation=_yaw(theta_rad))


def scene_update(scene: Scene) -> SceneUpdate:
    """Entities `robot/L/I/J`, `slot/L/I/J` and `links`; each update replaces the last (same ids)."""
    stamp = Timestamp.from_epoch_secs(scene.t_s)
    lifetime = Duration.from_secs(LIFETIME_S)
    entities = []
    for mark in scene.robots:
        colour = _level_colour(mark.level)
        arrow = ArrowPrimitive(
            pose=_pose(mark.x_m, mark.y_m, mark.theta_rad, 0.05),
            shaft_length=0.6 * ROBOT_LENGTH_M,
            shaft_diameter=0.12,
            head_length=0.4 * ROBOT_LENGTH_M,
            head_diameter=0.3,
            color=colour,
        )
        text = TextPrimitive(
            pose=_pose(mark.x_m, mark.y_m + 0.5, 0.0, 0.3),
            billboard=True,
            font_size=12.0,
            scale_invariant=True,
            color=colour,
            text=mark.label.key(),
        )
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=WORLD_FRAME,
                id=f"robot/{mark.label.key()}",
                lifetime=lifetime,
                arrows=[arrow],
                texts=[text],
            )
        )
    slot_size = Vector3(x=SLOT_DIAMETER_M, y=SLOT_DIAMETER_M, z=0.02)
    for mark in scene.slots:
        disc = CylinderPrimitive(
            pose=_pose(mark.x_m, mark.y_m, mark.theta_rad, 0.01),
            size=slot_size,
            bottom_scale=1.0,
            top_scale=1.0,
            color=_level_colour(mark.level, SLOT_ALPHA),
        )
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=WORLD_FRAME,
                id=f"slot/{mark.label.key()}",
                lifetime=lifetime,
                cylinders=[disc],
            )
        )
    points = []
    for link in scene.links:
        points += [
            Point3(x=link.start_m[0], y=link.start_m[1], z=0.05),
            Point3(x=link.end_m[0], y=link.end_m[1], z=0.05),
        ]
    if scene.separation_m > 0.0:  # discs touching: two robots exactly min_separation_m apart
        separation_size = Vector3(x=scene.separation_m, y=scene.separation_m, z=0.01)
        discs = [
            CylinderPrimitive(
                pose=_pose(mark.x_m, mark.y_m, 0.0, 0.005),
                size=separation_size,
                bottom_scale=1.0,
                top_scale=1.0,
                color=_level_colour(mark.level, SEPARATION_ALPHA),
            )
            for mark in scene.robots
        ]
        entities.append(
            SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="separation", lifetime=lifetime, cylinders=discs)
        )
    walls = [
        CylinderPrimitive(
            pose=_pose(x, y, 0.0, 0.25),
            size=Vector3(x=2.0 * radius, y=2.0 * radius, z=0.5),
            bottom_scale=1.0,
            top_scale=1.0,
            color=_colour(OBSTACLE_COLOUR),
        )
        for x, y, radius in scene.obstacles
    ]
    entities.append(
        SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="obstacles", lifetime=lifetime, cylinders=walls)
    )
    outlines = [
        LinePrimitive(
            type=LinePrimitiveLineType.LineLoop,
            thickness=0.08,
            points=[Point3(x=x, y=y, z=0.0) for x, y in corners],
            color=_colour(OBSTACLE_COLOUR),
        )
        for corners in scene.polygons
    ]
    entities.append(
        SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="polygons", lifetime=lifetime, lines=outlines)
    )
    ahead = [
        CylinderPrimitive(
            pose=_pose(x, y, 0.0, 0.01),
            size=Vector3(x=0.3, y=0.3, z=0.02),
            bottom_scale=1.0,
            top_scale=1.0,
            color=_colour(PLANNED_COLOUR),
        )
        for x, y in scene.planned
    ]
    entities.append(
        SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="planned", lifetime=lifetime, cylinders=ahead)
    )
    line = LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.05, points=points, color=_colour(LINK_COLOUR))
    entities.append(SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="links", lifetime=lifetime, lines=[line]))
    return SceneUpdate(entities=entities)


def frame_transforms(scene: Scene) -> FrameTransforms:
    stamp = Timestamp.from_epoch_secs(scene.t_s)
    transforms = []
    for mark in scene.robots:
        transforms.append(
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=robot_frame(mark),
                translation=Vector3(x=mark.x_m, y=mark.y_m, z=0.0),
                rotation=_yaw(mark.theta_rad),
            )
        )
    return FrameTransforms(transforms=transforms)


@functools.cache
def error_json_schema() -> dict[str, Any]:
    return FormationError.model_json_schema()


def encode_error(error: FormationError) -> bytes:
    return error.model_dump_json().encode()
