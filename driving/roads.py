"""Road geometry for the synthetic world: dense polylines (paths) and the road layouts built from them.

A `Path` is a polyline sampled every `ds` metres of arc length with heading and curvature; it
gives Frenet coordinates (s along, d to the left) for any point and offset polylines for lane and
road polygons. The layouts (`straight_road`, `curved_road`, `intersection`) return a `Layout`
in the *map frame*: the ego lane centreline passes through the origin heading +x, the opposite
(oncoming) lane is on the left, right-hand traffic. `driving.scenes` later moves everything into
the ego frame (SPEC 0). This module knows nothing about agents, planners or scoring.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

DS = 0.5  # path sampling step, metres
BACK = 40.0  # every road starts this far behind the ego (room for the history and followers)
SHAPE_STEP = 0.03  # rad of heading change between the points kept in stored polylines (~1.5 cm chord error at R = 30 m)
ROUTE_BACK, ROUTE_AHEAD = 10.0, 100.0  # the ego route spans this much road behind and ahead of the ego


@dataclass(frozen=True)
class Path:
    """A polyline with arc length `s`, heading `psi` and curvature `kappa`, all (N,) arrays."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray

    @classmethod
    def from_curvature(cls, kappa: np.ndarray, start: tuple[float, float, float], ds: float = DS) -> "Path":
        """Integrate a curvature profile sampled every `ds` from `start` = (x, y, psi) (midpoint rule)."""
        kappa = np.asarray(kappa, dtype=float)
        psi = start[2] + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
        mid = 0.5 * (psi[1:] + psi[:-1])
        x = start[0] + np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
        y = start[1] + np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
        return cls(np.arange(len(kappa)) * ds, x, y, psi, kappa)

    @classmethod
    def from_polyline(cls, points) -> "Path":
        """A stored polyline (e.g. a scene's route, a chord polyline) as a smooth path on the DS
        grid: resampled, each vertex's turn spread over 5 m of heading, positions re-integrated."""
        pts = np.asarray(points, dtype=float)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        pts = pts[np.concatenate([[True], seg > 1e-9])]
        s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
        grid = np.arange(0.0, s[-1] + 1e-9, DS)
        x, y = np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])
        heading = np.unwrap(np.arctan2(np.diff(y), np.diff(x)))
        heading = np.convolve(np.pad(heading, 5, mode="edge"), np.ones(11) / 11, mode="valid")
        kappa = np.concatenate([[0.0], np.diff(heading) / DS, [0.0]])
        return cls.from_curvature(kappa, (x[0], y[0], heading[0]))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x, self.y], axis=-1)

    def at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, psi) at arc length(s) `s`; beyond either end the end tangent is extended."""
        s = np.asarray(s, dtype=float)
        x, y, psi = (np.interp(s, self.s, v) for v in (self.x, self.y, self.psi))
        for end in (0, -1):
            over = s < self.s[0] if end == 0 else s > self.s[-1]
            x = np.where(over, self.x[end] + np.cos(self.psi[end]) * (s - self.s[end]), x)
            y = np.where(over, self.y[end] + np.sin(self.psi[end]) * (s - self.s[end]), y)
        return x, y, psi

    def slice(self, s0: float, s1: float) -> "Path":
        """The part with s in [s0, s1], arc length re-based to start at 0."""
        keep = (self.s >= s0 - 1e-9) & (self.s <= s1 + 1e-9)
        return Path(self.s[keep] - self.s[keep][0], self.x[keep], self.y[keep], self.psi[keep], self.kappa[keep])

    def offset(self, d) -> np.ndarray:
        """Points displaced by `d` (scalar or (N,)) along the left normal, (N, 2)."""
        return np.stack([self.x - d * np.sin(self.psi), self.y + d * np.cos(self.psi)], axis=-1)

    @cached_property
    def shape_mask(self) -> np.ndarray:
        """Samples that carry the shape: the ends, where straight and curved parts meet, and one
        sample per SHAPE_STEP of heading change; stored polylines keep only these."""
        keep = np.zeros(len(self.s), dtype=bool)
        keep[[0, -1]] = True
        bucket = np.floor(self.psi / SHAPE_STEP)
        keep[1:] |= bucket[1:] != bucket[:-1]
        bent = np.abs(self.kappa) > 1e-9
        keep[1:] |= bent[1:] != bent[:-1]
        keep[:-1] |= bent[1:] != bent[:-1]
        return keep

    def sparse(self, d: float = 0.0, s0: float = 0.0, s1: float | None = None) -> np.ndarray:
        """The offset polyline at `d` over s in [s0, s1], shape samples only, (M, 2)."""
        inside = np.flatnonzero((self.s >= s0 - 1e-9) & (self.s <= (self.length if s1 is None else s1) + 1e-9))
        keep = self.shape_mask[inside]
        keep[[0, -1]] = True
        idx = inside[keep]
        c, s = np.cos(self.psi[idx]), np.sin(self.psi[idx])
        return np.stack([self.x[idx] - d * s, self.y[idx] + d * c], axis=-1)

    def band(self, d_right: float, d_left: float, s0: float = 0.0, s1: float | None = None) -> np.ndarray:
        """The polygon between the offsets `d_right` < `d_left` over s in [s0, s1], (M, 2)."""
        return np.concatenate([self.sparse(d_right, s0, s1), self.sparse(d_left, s0, s1)[::-1]])

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frenet coordinates (s, d) of points (..., 2): nearest sample, refined on its segment."""
        pts = np.asarray(pts, dtype=float)
        flat = pts.reshape(-1, 2)
        d2 = (flat[:, None, 0] - self.x[None]) ** 2 + (flat[:, None, 1] - self.y[None]) ** 2
        i = np.argmin(d2, axis=1)
        c, sn = np.cos(self.psi[i]), np.sin(self.psi[i])
        rx, ry = flat[:, 0] - self.x[i], flat[:, 1] - self.y[i]
        along = rx * c + ry * sn
        inside = (i > 0) & (i < len(self.s) - 1)
        along = np.where(inside, np.clip(along, -0.5 * DS, 0.5 * DS), along)
        s = self.s[i] + along
        d = -rx * sn + ry * c
        return s.reshape(pts.shape[:-1]), d.reshape(pts.shape[:-1])


def curvature_profile(segments: list[tuple[float, float, float]], ds: float = DS) -> np.ndarray:
    """Piecewise-linear curvature: `segments` = [(length, kappa_start, kappa_end), ...]."""
    parts = []
    for length, k0, k1 in segments:
        n = max(1, int(round(length / ds)))
        parts.append(np.linspace(k0, k1, n, endpoint=False))
    return np.concatenate(parts + [[segments[-1][2]]])


def straight(x0: float, x1: float, y: float = 0.0) -> Path:
    n = int(round((x1 - x0) / DS)) + 1
    xs = x0 + DS * np.arange(n)
    return Path(DS * np.arange(n), xs, np.full(n, y), np.zeros(n), np.zeros(n))


@dataclass
class LaneSpec:
    id: str
    centerline: np.ndarray  # (M, 2)
    polygon: np.ndarray  # (K, 2)


@dataclass
class Layout:
    """A road layout in the map frame: the ego route, lanes, drivable polygons, named places."""

    route: Path
    road: Path  # the centreline of the ego lane on the ego's road (for placing agents)
    lane_width: float
    lanes: list[LaneSpec]
    drivable: list[np.ndarray]
    kind: str  # straight, curve, intersection
    info: dict = field(default_factory=dict)  # geometry facts for prompts and the teacher

    @cached_property
    def ego_s(self) -> float:
        """Route arc length of the map origin (where the ego lane passes the ego)."""
        return float(self.route.project(np.zeros((1, 2)))[0][0])


def _route(path: Path) -> Path:
    """The ego's route: the part of `path` from ROUTE_BACK behind to ROUTE_AHEAD ahead of the origin."""
    s0 = float(path.project(np.zeros((1, 2)))[0][0])
    return path.slice(s0 - ROUTE_BACK, s0 + ROUTE_AHEAD)


def _road_lanes(road: Path, w: float, tag: str, s0: float = 0.0, s1: float | None = None) -> list[LaneSpec]:
    return [
        LaneSpec(f"{tag}_ego", road.sparse(0.0, s0, s1), road.band(-w / 2, w / 2, s0, s1)),
        LaneSpec(f"{tag}_opp", road.sparse(w, s0, s1)[::-1], road.band(w / 2, 1.5 * w, s0, s1)),
    ]


def straight_road(w: float, length: float, shoulder: float = 0.0) -> Layout:
    """Two-lane two-way straight road along +x; an optional drivable shoulder on the right."""
    road = straight(-BACK, length)
    drivable = [road.band(-w / 2 - shoulder, 1.5 * w)]
    return Layout(_route(road), road, w, _road_lanes(road, w, "road"), drivable, "straight", {"shoulder": shoulder})


def curved_road(w: float, radius: float, angle: float, start: float, length: float, shoulder: float = 0.0) -> Layout:
    """A road that is straight up to x = `start`, then bends by `angle` (rad, + = left) with
    radius `radius` between 12 m clothoid transitions, then runs straight to `length` m of road."""
    sign = 1.0 if angle > 0 else -1.0
    k = sign / radius
    ramp = 12.0
    arc = max(0.0, abs(angle) * radius - ramp)
    before = start + BACK
    after = max(10.0, length + BACK - before - arc - 2 * ramp)
    kappa = curvature_profile([(before, 0, 0), (ramp, 0, k), (arc, k, k), (ramp, k, 0), (after, 0, 0)])
    road = Path.from_curvature(kappa, (-BACK, 0.0, 0.0))
    drivable = [road.band(-w / 2 - shoulder, 1.5 * w)]
    info = {"radius": radius, "angle": float(sign * (arc + ramp) * abs(k)), "start": start, "shoulder": shoulder}
    return Layout(_route(road), road, w, _road_lanes(road, w, "road"), drivable, "curve", info)


def _turn_path(w: float, dist: float, turn: int, radius: float, after: float) -> Path:
    """Ego lane -> clothoid-arc-clothoid quarter turn -> the crossing road lane (turn = +1 left, -1 right)."""
    k = turn / radius
    ramp = min(6.0, 0.5 * radius * math.pi / 2)
    bend = curvature_profile([(ramp, 0, k), (radius * math.pi / 2 - ramp, k, k), (ramp, k, 0)])[:-1]
    bend *= (turn * math.pi / 2) / np.sum(0.5 * (bend[1:] + bend[:-1]) * DS)  # exactly a quarter turn
    shape_x = Path.from_curvature(bend, (0.0, 0.0, 0.0)).x[-1]
    target_x = dist + (1.5 * w if turn > 0 else 0.5 * w)
    kappa = np.concatenate([np.zeros(int(round((target_x - shape_x + BACK) / DS))), bend, np.zeros(int(after / DS))])
    kappa *= (turn * math.pi / 2) / np.sum(0.5 * (kappa[1:] + kappa[:-1]) * DS)  # exactly a quarter turn
    path = Path.from_curvature(kappa, (0.0, 0.0, 0.0))
    shift = target_x - path.x[-1]  # slide along the straight approach so the exit is on the lane centre
    return Path(path.s, path.x + shift, path.y, path.psi, path.kappa)


def _fillet(corner: tuple[float, float], qx: float, qy: float, radius: float) -> np.ndarray:
    """Drivable corner piece between two perpendicular road edges meeting at `corner`; (qx, qy)
    point from the corner into the non-drivable quadrant; the curb is a quarter circle."""
    cx, cy = corner[0] + qx * radius, corner[1] + qy * radius
    theta = np.linspace(0.0, math.pi / 2, 12)
    arc = np.stack([cx - qx * radius * np.cos(theta), cy - qy * radius * np.sin(theta)], axis=-1)
    grow = 0.3  # overlap the road polygons so the union has no seams
    return np.concatenate([[[corner[0] - qx * grow, corner[1] - qy * grow]], arc])


def intersection(w: float, dist: float, turn: int, radius: float, tee: bool, length: float = 70.0) -> Layout:
    """An ego road meeting a two-lane crossing road whose near edge is at x = `dist`.

    turn: 0 straight on, +1 left, -1 right. `tee`: the ego road ends at the crossing road (a T
    junction; only turns are possible). The crossing road spans x in [dist, dist + 2w]; its lane
    heading -y (to the ego's right) is the near one.
    """
    far = dist + 2 * w
    end = far + 1.0 if tee else far + length
    road = straight(-BACK, end)
    # The crossing road's centreline heads +y; its left normal points to -x (towards the ego).
    cross = Path.from_curvature(np.zeros(int(2 * length / DS) + 1), (dist + w, -length, math.pi / 2))
    edge = 1.0  # a drivable margin (gutter, parking strip) along both sides of the crossing road
    drivable = [road.band(-w / 2, 1.5 * w), cross.band(-w - edge, w + edge)]
    curb_right = radius - w / 2 + 1.0 if turn < 0 else 4.0
    drivable.append(_fillet((dist - edge, -w / 2), -1, -1, curb_right))
    drivable.append(_fillet((dist - edge, 1.5 * w), -1, 1, 4.0))
    if not tee:
        drivable.append(_fillet((far + edge, -w / 2), 1, -1, 4.0))
        drivable.append(_fillet((far + edge, 1.5 * w), 1, 1, 4.0))
    lanes = _road_lanes(road, w, "road", 0.0, dist + BACK)
    if not tee:
        lanes += _road_lanes(road, w, "exit", far + BACK, road.length)
    lanes.append(LaneSpec("cross_up", cross.sparse(-w / 2), cross.band(-w, 0.0)))  # heads +y, far side
    lanes.append(LaneSpec("cross_down", cross.sparse(w / 2)[::-1], cross.band(0.0, w)))  # heads -y, near side
    if turn == 0:
        route = _route(road if not tee else straight(-BACK, far))
    else:
        route = _route(_turn_path(w, dist, turn, radius, length))
        inside = (route.x > dist - 15) & (route.x < far + 1) & (np.abs(route.y) < 1.5 * w + 15)
        s_in = route.s[inside]
        s0, s1 = s_in[0], s_in[-1]
        lanes.append(LaneSpec("turn", route.sparse(0.0, s0, s1), route.band(-w / 2, w / 2, s0, s1)))
    info = {"dist": dist, "far": far, "turn": turn, "radius": radius, "tee": tee}
    return Layout(route, road, w, lanes, drivable, "intersection", info)
