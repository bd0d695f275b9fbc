"""Converters from real dataset caches to the sample schema (issue 2 item 8).

The real nuScenes and NAVSIM caches cannot be fetched here, so this module fixes the interface
and the field mapping and ships one working converter for a simple, documented dict layout in
*global* coordinates (`GlobalRecordConverter`), which is what an exporter from either devkit
writes. A devkit-specific converter only has to fill that layout (see `FIELD_MAP`).

Record layout (all positions global, metres; headings radians, counter-clockwise):

    {"token": str,                                   # -> sample_id
     "ego": {"x", "y", "heading",                    # pose at t = 0
             "vx", "vy", "ax", "ay"},                # already in the ego frame (as both devkits give)
     "history": [[x, y, heading]] * 3,               # t = -1.5, -1.0, -0.5 s
     "future": [[x, y, heading]] * 8,                # t = 0.5 ... 4.0 s (the expert)
     "command": "Go Straight" | "Turn Left" | "Turn Right" | [left, straight, right] one-hot | absent,
     "frames": [path] * 4,                           # optional camera paths at -1.5 ... 0 s
     "agents": [{"id", "type", "length", "width",    # type: a devkit category name or a schema type
                 "boxes": [[x, y, heading]] * 11}],  # t = 0 ... 5 s every 0.5 s
     "drivable_area": [[[x, y], ...], ...],
     "lanes": [{"id", "polygon": [[x, y]...], "centerline": [[x, y]...]}],
     "route": [[x, y], ...],
     "traffic_lights": [{"id", "stop_line": [[x, y], [x, y]], "states": [str] * 11}],  # optional
     "speed_limit": float,                           # optional, m/s
     "reference_progress": float}                    # optional; else computed (driving.reference)

Missing commands follow the paper's nuScenes rule (`command_from_future`): the point ~20 m along
the expert path is Turn Left if its lateral offset is >= 2 m, Turn Right if <= -2 m.
Frame paths are carried verbatim in `input.frames` (the schema keeps paths, not pixels).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Protocol

import numpy as np

from driving.prompts import INSTRUCTION
from driving.reference import reference_for_scene
from driving.schema import (AGENT_TYPES, NAV_COMMANDS, Agent, Lane, PolicyInput, Sample, SchemaError, Scene,
                            TrafficLight)



class SampleConverter(Protocol):
    """Turns one record of some dataset cache into a validated `Sample`."""

    def convert(self, record: Mapping[str, Any]) -> Sample: ...


@dataclass(frozen=True)
class FieldMapping:
    field: str  # schema field
    nuscenes: str  # where an exporter finds it in nuScenes (devkit names)
    navsim: str  # where an exporter finds it in NAVSIM
    note: str = ""


FIELD_MAP = (
    FieldMapping("sample_id", "sample token", "SceneMetadata.initial_token"),
    FieldMapping("input.frames", "CAM_FRONT sample_data filenames at -1.5/-1.0/-0.5/0 s",
                 "Camera cam_f0 image paths of the 4 history frames", "paths only"),
    FieldMapping("input.velocity / acceleration", "CAN bus pose velocity/accel, ego frame",
                 "EgoStatus.ego_velocity / ego_acceleration (ego frame)"),
    FieldMapping("input.history", "ego_pose at -1.5/-1.0/-0.5 s", "EgoStatus.ego_pose of the history frames",
                 "global -> ego frame here"),
    FieldMapping("input.nav_command", "none: command_from_future (20 m, +-2 m rule)",
                 "EgoStatus.driving_command one-hot [left, straight, right]"),
    FieldMapping("expert", "ego_pose at 0.5 ... 4.0 s", "future ego poses (8 at 0.5 s)", "global -> ego frame"),
    FieldMapping("scene.drivable_area", "map expansion drivable_area polygons",
                 "map layers DRIVABLE_AREA (roadblocks, intersections, car parks)"),
    FieldMapping("scene.lanes", "lane and lane_connector polygons + arcline centrelines",
                 "LANE / LANE_CONNECTOR polygons and baseline paths"),
    FieldMapping("scene.route", "lanes along the expert future, chained", "route_lane_ids' baseline paths"),
    FieldMapping("scene.agents", "sample_annotation boxes per instance, 0-5 s at 2 Hz",
                 "Annotations boxes per track_token over the future frames", "category -> AGENT_TYPES"),
    FieldMapping("scene.traffic_lights", "none (nuScenes has no light states)",
                 "traffic_light_status per lane connector, with its stop line"),
    FieldMapping("scene.reference_progress", "computed: driving.reference.reference_for_scene",
                 "PDM-Closed progress from the metric cache, or computed"),
)

_TYPE_PREFIXES = (
    ("vehicle.bicycle", "bicycle"), ("vehicle.motorcycle", "bicycle"), ("vehicle", "vehicle"),
    ("human", "pedestrian"), ("pedestrian", "pedestrian"), ("bicycle", "bicycle"),
    ("movable_object", "static"), ("static", "static"), ("traffic_cone", "static"), ("barrier", "static"),
    ("czone_sign", "static"), ("generic_object", "static"),
)


def agent_type(category: str) -> str:
    """A nuScenes / NAVSIM category name (or a schema type) as one of AGENT_TYPES."""
    name = category.lower()
    if name in AGENT_TYPES:
        return name
    for prefix, kind in _TYPE_PREFIXES:
        if name.startswith(prefix):
            return kind
    raise SchemaError("agents.type", f"unknown agent category {category!r}")


def command_from_future(future_ego: np.ndarray, reach: float = 20.0, threshold: float = 2.0) -> str:
    """The paper's nuScenes navigation rule on the ego-frame expert path (positions (N, >=2))."""
    pts = np.concatenate([[[0.0, 0.0]], np.asarray(future_ego, dtype=float)[:, :2]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    y = float(np.interp(min(reach, s[-1]), s, pts[:, 1]))
    return "Turn Left" if y >= threshold else "Turn Right" if y <= -threshold else "Go Straight"


def _command(value: Any, future_ego: np.ndarray) -> str:
    if value is None:
        return command_from_future(future_ego)
    if isinstance(value, str):
        if value not in NAV_COMMANDS:
            raise SchemaError("command", f"expected one of {list(NAV_COMMANDS)}, got {value!r}")
        return value
    hot = _array([list(value)], "command", len(value))[0] if len(value) >= 3 else None
    if hot is None:
        raise SchemaError("command", "expected a one-hot [left, straight, right, ...]")
    if hot[:3].max() <= 0 or hot[3:].max(initial=0.0) > hot[:3].max():
        return command_from_future(future_ego)  # NAVSIM's fourth entry: the log has no command ("unknown")
    return ("Turn Left", "Go Straight", "Turn Right")[int(np.argmax(hot[:3]))]


def _array(value: Any, where: str, dim: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SchemaError(where, f"expected numbers ({exc})") from exc
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise SchemaError(where, f"expected a list of {dim}-vectors")
    return arr


@dataclass(frozen=True)
class _Pose:
    x: float
    y: float
    heading: float

    def points(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        c, s = math.cos(self.heading), math.sin(self.heading)
        dx, dy = xy[..., 0] - self.x, xy[..., 1] - self.y
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)

    def poses(self, p) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        psi = np.angle(np.exp(1j * (p[..., 2] - self.heading)))
        return np.concatenate([self.points(p[..., :2]), psi[..., None]], axis=-1)

    def xy(self, value: Any, where: str) -> list:
        """Validated global points -> ego-frame lists."""
        return self.points(_array(value, where, 2)).tolist()

    def xyh(self, value: Any, where: str) -> np.ndarray:
        """Validated global poses -> ego-frame array."""
        return self.poses(_array(value, where, 3))


class GlobalRecordConverter:
    """The record layout of the module docstring -> Sample (ego frame at t = 0)."""

    def convert(self, record: Mapping[str, Any]) -> Sample:
        try:
            ego = record["ego"]
            pose = _Pose(float(ego["x"]), float(ego["y"]), float(ego["heading"]))
            motion = {k: float(ego[k]) for k in ("vx", "vy", "ax", "ay")}
        except (KeyError, TypeError, ValueError) as exc:
            raise SchemaError("ego", f"expected x, y, heading, vx, vy, ax, ay ({exc})") from exc
        future = pose.xyh(record.get("future"), "future")
        lanes, agents, lights = record.get("lanes", []), record.get("agents", []), record.get("traffic_lights", [])
        scene = Scene(
            drivable_area=[pose.xy(p, f"drivable_area[{i}]") for i, p in enumerate(record.get("drivable_area", []))],
            lanes=[Lane(str(x["id"]), pose.xy(x["polygon"], f"lanes[{i}].polygon"),
                        pose.xy(x["centerline"], f"lanes[{i}].centerline")) for i, x in enumerate(lanes)],
            route=pose.xy(record.get("route"), "route"),
            agents=[Agent(str(a["id"]), agent_type(str(a["type"])), float(a["length"]), float(a["width"]),
                          pose.xyh(a["boxes"], f"agents[{i}].boxes").tolist()) for i, a in enumerate(agents)],
            traffic_lights=[TrafficLight(str(t["id"]), pose.xy(t["stop_line"], f"traffic_lights[{i}].stop_line"),
                                         list(t["states"])) for i, t in enumerate(lights)],
            reference_progress=0.0,
            ego_velocity=[motion["vx"], motion["vy"]],
            ego_acceleration=[motion["ax"], motion["ay"]],
            speed_limit=float(record.get("speed_limit", 13.9)),
            scenario=str(record.get("scenario", "real")),
        )
        inp = PolicyInput(INSTRUCTION, [str(f) for f in record.get("frames", [])], list(scene.ego_velocity),
                          list(scene.ego_acceleration), pose.xyh(record.get("history"), "history").tolist(),
                          _command(record.get("command"), future))
        sample = Sample(str(record["token"]), inp, future.tolist(), scene, meta={"source": record.get("source", "")})
        sample = Sample.from_dict(sample.to_dict())  # validate shapes and values (names the bad field)
        given = record.get("reference_progress")
        sample.scene.reference_progress = float(given) if given is not None else reference_for_scene(sample.scene)
        return sample
