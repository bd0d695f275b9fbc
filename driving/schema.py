"""Sample and scene schema (SPEC 0, 2.3): plain dataclasses that round-trip through JSON.

Everything is in the ego frame at t = 0: origin at the rear-axle centre, x forward, y left,
heading psi counter-clockwise in radians. `Sample.from_dict` validates and raises `SchemaError`
naming the offending field (e.g. ``scene.agents[3].boxes``). This module knows nothing about
rewards, models or how scenes are generated.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

SCHEMA_VERSION = 1
NAV_COMMANDS = ("Go Straight", "Turn Left", "Turn Right")
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle", "static")
LIGHT_STATES = ("red", "yellow", "green")
FUTURE_TIMES = tuple(0.5 * (k + 1) for k in range(8))  # 0.5 ... 4.0 s
HISTORY_TIMES = (-1.5, -1.0, -0.5)  # past ego poses carried in the input
AGENT_DT = 0.5  # logged agent boxes are sampled every 0.5 s from t = 0 (2 Hz)
AGENT_STEPS = 11  # 0.0 ... 5.0 s


class SchemaError(ValueError):
    """A sample or scene that does not match the schema; `field` names the bad field."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


def _finite(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise SchemaError(where, f"expected a number, got {type(x).__name__}")
    try:
        finite = math.isfinite(x)
    except OverflowError:  # a JSON integer beyond any float, e.g. 10**400
        finite = False
    if not finite:
        raise SchemaError(where, "expected a finite number")
    return float(x)


def _points(value: Any, where: str, dim: int, count: int | None = None, min_count: int = 0) -> list[list[float]]:
    if not isinstance(value, (list, tuple)):
        raise SchemaError(where, f"expected a list of {dim}-vectors")
    if count is not None and len(value) != count:
        raise SchemaError(where, f"expected {count} points, got {len(value)}")
    if len(value) < min_count:
        raise SchemaError(where, f"expected at least {min_count} points, got {len(value)}")
    out = []
    for i, p in enumerate(value):
        if not isinstance(p, (list, tuple)) or len(p) != dim:
            raise SchemaError(f"{where}[{i}]", f"expected {dim} numbers")
        out.append([_finite(c, f"{where}[{i}]") for c in p])
    return out


def _get(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict):
        raise SchemaError(where, "expected an object")
    if key not in d:
        raise SchemaError(f"{where}.{key}" if where else key, "missing")
    return d[key]


def _str(value: Any, where: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise SchemaError(where, "expected a string")
    if choices is not None and value not in choices:
        raise SchemaError(where, f"expected one of {list(choices)}, got {value!r}")
    return value


@dataclass
class Agent:
    """One logged agent. `boxes[k]` = (x, y, psi) of the box centre at t = k * AGENT_DT."""

    id: str
    type: str  # one of AGENT_TYPES
    length: float
    width: float
    boxes: list[list[float]]

    @classmethod
    def from_dict(cls, d: Any, where: str) -> "Agent":
        length = _finite(_get(d, "length", where), f"{where}.length")
        width = _finite(_get(d, "width", where), f"{where}.width")
        if length <= 0 or width <= 0:
            raise SchemaError(f"{where}.length" if length <= 0 else f"{where}.width", "must be positive")
        return cls(
            id=_str(_get(d, "id", where), f"{where}.id"),
            type=_str(_get(d, "type", where), f"{where}.type", AGENT_TYPES),
            length=length,
            width=width,
            boxes=_points(_get(d, "boxes", where), f"{where}.boxes", 3, count=AGENT_STEPS),
        )


@dataclass
class Lane:
    """A lane: its polygon and its centreline, both in the ego frame."""

    id: str
    polygon: list[list[float]]
    centerline: list[list[float]]

    @classmethod
    def from_dict(cls, d: Any, where: str) -> "Lane":
        return cls(
            id=_str(_get(d, "id", where), f"{where}.id"),
            polygon=_points(_get(d, "polygon", where), f"{where}.polygon", 2, min_count=3),
            centerline=_points(_get(d, "centerline", where), f"{where}.centerline", 2, min_count=2),
        )


@dataclass
class TrafficLight:
    """A signal controlling the ego's route: its stop line and its state every AGENT_DT from t = 0."""

    id: str
    stop_line: list[list[float]]  # two points across the ego lane
    states: list[str]  # AGENT_STEPS entries of LIGHT_STATES

    @classmethod
    def from_dict(cls, d: Any, where: str) -> "TrafficLight":
        states = _get(d, "states", where)
        if not isinstance(states, list) or len(states) != AGENT_STEPS:
            raise SchemaError(f"{where}.states", f"expected {AGENT_STEPS} light states")
        return cls(
            id=_str(_get(d, "id", where), f"{where}.id"),
            stop_line=_points(_get(d, "stop_line", where), f"{where}.stop_line", 2, count=2),
            states=[_str(s, f"{where}.states[{i}]", LIGHT_STATES) for i, s in enumerate(states)],
        )


@dataclass
class Scene:
    """Everything the scorers need (SPEC 2.3)."""

    drivable_area: list[list[list[float]]]  # polygons; their union is the drivable area
    lanes: list[Lane]
    route: list[list[float]]  # the ego route centreline, a polyline starting near the ego
    agents: list[Agent]
    traffic_lights: list[TrafficLight]
    reference_progress: float  # metres along `route` of the PDM-Closed-like reference planner
    ego_velocity: list[float]  # (vx, vy) at t = 0, m/s (the same as the sample's input)
    ego_acceleration: list[float]  # (ax, ay) at t = 0, m/s^2
    speed_limit: float = 13.9  # m/s on the route
    scenario: str = "free"  # generator tag: free, follow, turn, crossing, bypass, light, ...

    @classmethod
    def from_dict(cls, d: Any, where: str = "scene") -> "Scene":
        polys = _get(d, "drivable_area", where)
        if not isinstance(polys, list) or not polys:
            raise SchemaError(f"{where}.drivable_area", "expected a non-empty list of polygons")
        return cls(
            drivable_area=[
                _points(p, f"{where}.drivable_area[{i}]", 2, min_count=3) for i, p in enumerate(polys)
            ],
            lanes=[Lane.from_dict(x, f"{where}.lanes[{i}]") for i, x in enumerate(_list(d, "lanes", where))],
            route=_points(_get(d, "route", where), f"{where}.route", 2, min_count=2),
            agents=[Agent.from_dict(x, f"{where}.agents[{i}]") for i, x in enumerate(_list(d, "agents", where))],
            traffic_lights=[
                TrafficLight.from_dict(x, f"{where}.traffic_lights[{i}]")
                for i, x in enumerate(_list(d, "traffic_lights", where))
            ],
            reference_progress=_finite(_get(d, "reference_progress", where), f"{where}.reference_progress"),
            ego_velocity=_points([_get(d, "ego_velocity", where)], f"{where}.ego_velocity", 2)[0],
            ego_acceleration=_points([_get(d, "ego_acceleration", where)], f"{where}.ego_acceleration", 2)[0],
            speed_limit=_finite(d.get("speed_limit", 13.9), f"{where}.speed_limit"),
            scenario=_str(d.get("scenario", "free"), f"{where}.scenario"),
        )


def _list(d: Any, key: str, where: str) -> list:
    value = _get(d, key, where)
    if not isinstance(value, list):
        raise SchemaError(f"{where}.{key}", "expected a list")
    return value


@dataclass
class PolicyInput:
    """What the policy sees: z = (instruction, frames, ego state, nav command) (SPEC 0)."""

    instruction: str
    frames: list[str]  # image paths at t = -1.5, -1.0, -0.5, 0 s; empty for text-only policies
    velocity: list[float]  # (vx, vy) m/s
    acceleration: list[float]  # (ax, ay) m/s^2
    history: list[list[float]]  # past ego poses (x, y, psi) at HISTORY_TIMES
    nav_command: str  # one of NAV_COMMANDS

    @classmethod
    def from_dict(cls, d: Any, where: str = "input") -> "PolicyInput":
        frames = _list(d, "frames", where)
        return cls(
            instruction=_str(_get(d, "instruction", where), f"{where}.instruction"),
            frames=[_str(f, f"{where}.frames[{i}]") for i, f in enumerate(frames)],
            velocity=_points([_get(d, "velocity", where)], f"{where}.velocity", 2)[0],
            acceleration=_points([_get(d, "acceleration", where)], f"{where}.acceleration", 2)[0],
            history=_points(_get(d, "history", where), f"{where}.history", 3, count=len(HISTORY_TIMES)),
            nav_command=_str(_get(d, "nav_command", where), f"{where}.nav_command", NAV_COMMANDS),
        )


@dataclass
class Sample:
    """One driving situation xi with its target (SPEC 0)."""

    sample_id: str
    input: PolicyInput
    expert: list[list[float]]  # eight future poses (x, y, psi) at FUTURE_TIMES
    scene: Scene
    schema_version: int = SCHEMA_VERSION
    meta: dict[str, Any] = field(default_factory=dict)  # free-form, e.g. generator seed

    @classmethod
    def from_dict(cls, d: Any) -> "Sample":
        version = _get(d, "schema_version", "")
        if version != SCHEMA_VERSION:
            raise SchemaError("schema_version", f"expected {SCHEMA_VERSION}, got {version!r}")
        meta = d.get("meta", {})
        if not isinstance(meta, dict):
            raise SchemaError("meta", "expected an object")
        return cls(
            sample_id=_str(_get(d, "sample_id", ""), "sample_id"),
            input=PolicyInput.from_dict(_get(d, "input", "")),
            expert=_points(_get(d, "expert", ""), "expert", 3, count=len(FUTURE_TIMES)),
            scene=Scene.from_dict(_get(d, "scene", "")),
            schema_version=version,
            meta=meta,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
