"""NAVSIM v1 PDM score of eight planned poses in a scene (SPEC 2.2).

    PDMS = NC x DAC x (5 EP + 5 TTC + 2 C) / 12

The poses are simulated closed-loop (`driving.metrics.tracker`); the 41 simulated states carry
the ego footprint (5.176 m x 2.297 m, centre 1.461 m ahead of the rear axle). Agents come from
`driving.metrics.scene_data` (logged boxes interpolated to 0.1 s). The rules follow NAVSIM v1.1's
PDMScorer; docs/METRICS.md lists every departure. The ones made here:

- Red lights (SPEC leaves it open): a red light's stop line is a static obstacle for NC while the
  light is red, the way PDM-Closed's observation blocks red-light lanes; crossing it while moving
  is an at-fault static collision (NC = 0.5). NAVSIM v1 ignores red lights in the score. A stop line
  the ego footprint already overlaps at t = 0 is ignored; TTC ignores stop lines (as NAVSIM does).
- The scene has no intersection layer, so TTC's "ego inside an intersection" clause is dropped;
  "across lanes" uses the scene's lane polygons, "off-road" its drivable area.
- Agent speeds (for "stopped") come from the logged 0.5 s displacements, at the collision time.
- EP divides by max(own progress x NC x DAC, scene.reference_progress); the reference planner's
  progress is precomputed in the scene rather than scored alongside.
- Poses that are not finite or exceed 1e4 m / rad score 0 with DAC = 0 (no simulation is run).

`pdm_score` never raises for an (8, 3) array of numbers; it raises ValueError for other shapes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from driving.geometry import box_corners, obb_overlap, points_strictly_inside
from driving.metrics.comfort import comfort_failures
from driving.metrics.scene_data import STOPPED_SPEED, SceneArrays, scene_arrays
from driving.metrics.tracker import NUM_STATES, SimulatedStates, initial_steering, simulate
from driving.schema import Scene

EGO_LENGTH, EGO_WIDTH = 5.176, 2.297
EGO_REAR_TO_CENTER = 1.461
EGO_HALF_LENGTH, EGO_HALF_WIDTH = 0.5 * EGO_LENGTH, 0.5 * EGO_WIDTH
EGO_RADIUS = math.hypot(EGO_HALF_LENGTH, EGO_HALF_WIDTH)
EGO_MOVING_SPEED = 0.05  # m/s: at or below, the ego is stopped and never at fault
TTC_MIN_SPEED = 5e-3  # m/s: TTC is not checked below this ego speed
TTC_LOOKAHEAD_STEPS = (0, 3, 6, 9)  # 0, 0.3, 0.6, 0.9 s
AHEAD_ANGLE = math.radians(30.0)
BEHIND_ANGLE = math.radians(150.0)
PROGRESS_THRESHOLD = 5.0  # m
WEIGHT_EP, WEIGHT_TTC, WEIGHT_C = 5.0, 5.0, 2.0
COORD_LIMIT = 1e4


@dataclass(frozen=True)
class PDMResult:
    """Sub-scores in [0, 1], the PDMS, and the raw progress in metres along the route."""

    nc: float
    dac: float
    ep: float
    ttc: float
    comfort: float
    score: float
    progress: float
    collided_with: str | None = None  # id of the agent of the worst at-fault collision
    touched: tuple[str, ...] = ()  # every agent the footprint overlapped, at fault or not
    ttc_with: str | None = None
    comfort_failures: tuple[str, ...] = ()


@dataclass
class _Ego:
    """Ego footprint per simulated state, arrays (41,)."""

    states: SimulatedStates
    cx: np.ndarray
    cy: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    corners: np.ndarray  # (41, 4, 2) FL, RL, RR, FR


def simulate_in_scene(poses, scene: Scene) -> SimulatedStates:
    """The 41 simulated ego states for eight poses, from the scene's initial ego state."""
    vx, _ = scene.ego_velocity
    ax, ay = scene.ego_acceleration
    return simulate(np.asarray(poses, dtype=float), vx, ax, initial_steering(vx, ay))


def _ego(states: SimulatedStates) -> _Ego:
    c, s = np.cos(states.heading), np.sin(states.heading)
    cx, cy = states.x + EGO_REAR_TO_CENTER * c, states.y + EGO_REAR_TO_CENTER * s
    return _Ego(states, cx, cy, c, s, box_corners(cx, cy, states.heading, EGO_LENGTH, EGO_WIDTH))


def _overlaps(ex, ey, ec, es, t_idx, arrays: SceneArrays, active_only: bool = True) -> np.ndarray:
    """Ego boxes (shape S) against every agent at state indices t_idx (shape S) -> bool (A, *S);
    a bounding-circle prefilter keeps the separating-axis test to nearby pairs. `active_only`: an
    agent counts only where it is active (a stop line while its light is red)."""
    ax, ay = arrays.x[:, t_idx], arrays.y[:, t_idx]
    near = (ax - ex) ** 2 + (ay - ey) ** 2 <= (EGO_RADIUS + arrays.radius.reshape((-1,) + (1,) * ex.ndim)) ** 2
    if active_only:
        near &= arrays.active[:, t_idx]
    hit = np.zeros(near.shape, dtype=bool)
    idx = np.nonzero(near)
    if idx[0].size:
        a, s = idx[0], idx[1:]
        hit[idx] = obb_overlap(ex[s], ey[s], ec[s], es[s], EGO_HALF_LENGTH, EGO_HALF_WIDTH,
                               ax[idx], ay[idx], arrays.cos[:, t_idx][idx], arrays.sin[:, t_idx][idx],
                               arrays.half_length[a], arrays.half_width[a])
    return hit


def _in_multiple_lanes(corners: np.ndarray, arrays: SceneArrays) -> bool:
    """NAVSIM's rule: corners in more than one lane polygon and no lane holding all four."""
    counts = [int(points_strictly_inside(lane, corners).sum()) for lane in arrays.lanes]
    return sum(c > 0 for c in counts) > 1 and not any(c == 4 for c in counts)


def _bearing(ego: _Ego, k: int, px: float, py: float) -> float:
    """|angle| between the ego heading at state k and the direction from its rear axle to (px, py)."""
    st = ego.states
    angle = math.atan2(py - st.y[k], px - st.x[k]) - st.heading[k]
    return abs((angle + math.pi) % (2.0 * math.pi) - math.pi)


def _front_bumper_hits(ego: _Ego, k: int, arrays: SceneArrays, a: int) -> bool:
    (flx, fly), (frx, fry) = ego.corners[k, 0], ego.corners[k, 3]
    return bool(obb_overlap(0.5 * (flx + frx), 0.5 * (fly + fry), ego.cos[k], ego.sin[k], 0.0, EGO_HALF_WIDTH,
                            arrays.x[a, k], arrays.y[a, k], arrays.cos[a, k], arrays.sin[a, k],
                            arrays.half_length[a], arrays.half_width[a]))


def _at_fault(ego: _Ego, k: int, a: int, arrays: SceneArrays, offroad: np.ndarray) -> bool:
    """nuPlan's collision classification at the first state k where the ego touches agent a."""
    if abs(ego.states.speed[k]) <= EGO_MOVING_SPEED:
        return False  # stopped ego
    if arrays.is_static[a] or arrays.speed[a, k] <= STOPPED_SPEED:
        return True  # stopped track
    if _bearing(ego, k, arrays.x[a, k], arrays.y[a, k]) > BEHIND_ANGLE:
        return False  # rear-ended by the agent
    if _front_bumper_hits(ego, k, arrays, a):
        return True  # active front collision
    return bool(offroad[k]) or _in_multiple_lanes(ego.corners[k], arrays)  # lateral collision


def _no_collision(ego: _Ego, arrays: SceneArrays, offroad: np.ndarray) -> tuple[float, str | None, tuple[str, ...]]:
    steps = np.arange(NUM_STATES)
    hit = _overlaps(ego.cx, ego.cy, ego.cos, ego.sin, steps, arrays)
    # Already on the stop line at t = 0, whatever its light shows then: a light that turns red
    # while the ego clears the line is not a red light run.
    start = _overlaps(ego.cx[:1], ego.cy[:1], ego.cos[:1], ego.sin[:1], steps[:1], arrays, active_only=False)[:, 0]
    hit[arrays.is_stop_line & start] = False
    nc, culprit = 1.0, None
    touched = np.flatnonzero(hit.any(axis=1))
    for a in touched:
        k = int(np.argmax(hit[a]))
        if _at_fault(ego, k, int(a), arrays, offroad):
            value = 0.5 if arrays.is_static[a] else 0.0
            if value < nc:
                nc, culprit = value, arrays.ids[a]
    return nc, culprit, tuple(arrays.ids[a] for a in touched)


def _time_to_collision(ego: _Ego, arrays: SceneArrays, offroad: np.ndarray) -> tuple[float, str | None]:
    speed = np.abs(ego.states.speed)
    look = np.array(TTC_LOOKAHEAD_STEPS)
    shift = speed[:, None] * look[None, :] * 0.1  # (41, 4) metres along the heading
    ex, ey = ego.cx[:, None] + shift * ego.cos[:, None], ego.cy[:, None] + shift * ego.sin[:, None]
    ec, es = np.repeat(ego.cos[:, None], len(look), 1), np.repeat(ego.sin[:, None], len(look), 1)
    t_idx = np.arange(NUM_STATES)[:, None] + look[None, :]
    hit = _overlaps(ex, ey, ec, es, t_idx, arrays)  # (A, 41, 4)
    hit &= (speed >= TTC_MIN_SPEED)[None, :, None]
    hit[arrays.is_stop_line] = False
    flat = hit.reshape(len(arrays.ids), NUM_STATES * len(look))
    for a in np.flatnonzero(flat.any(axis=1)):
        k, j = divmod(int(np.argmax(flat[a])), len(look))
        t = k + int(look[j])
        bearing = _bearing(ego, k, arrays.x[a, t], arrays.y[a, t])
        off_lane = bool(offroad[k]) or _in_multiple_lanes(ego.corners[k], arrays)
        if bearing < AHEAD_ANGLE or (off_lane and bearing <= BEHIND_ANGLE):
            return 0.0, arrays.ids[a]
    return 1.0, None


def _progress(ego: _Ego, arrays: SceneArrays) -> float:
    s, _ = arrays.route.project(np.array([[ego.cx[0], ego.cy[0]], [ego.cx[-1], ego.cy[-1]]]))
    return max(0.0, float(s[1] - s[0]))


def _ego_progress(progress: float, multiplier: float, reference: float) -> float:
    """SPEC 2.2: progress times NC x DAC over the larger of it and the reference's; 1 if both are
    below 5 m, except where NC x DAC = 0, which is 0: NAVSIM v1.1's scorer, which SPEC 2.2 says to
    follow (`PDMScorer._aggregate_scores` zeroes the below-threshold EP of a proposal whose
    multiplicative metrics are 0); SPEC's one-line summary leaves that case out. The PDMS is 0
    there either way."""
    own = progress * multiplier
    best = max(own, reference)
    if best > PROGRESS_THRESHOLD:
        return own / best
    return 1.0 if multiplier > 0.0 else 0.0


def pdm_score(poses, scene: Scene) -> PDMResult:
    """The PDM score of eight poses (8, 3) in the ego frame, in `scene` (SPEC 2.2)."""
    p = np.asarray(poses, dtype=float)
    if p.shape != (8, 3):
        raise ValueError(f"expected poses of shape (8, 3), got {p.shape}")
    if not np.all(np.isfinite(p)) or np.abs(p).max() > COORD_LIMIT:
        return PDMResult(nc=1.0, dac=0.0, ep=0.0, ttc=0.0, comfort=0.0, score=0.0, progress=0.0,
                         comfort_failures=("invalid poses",))
    arrays = scene_arrays(scene)
    ego = _ego(simulate_in_scene(p, scene))
    offroad = ~points_strictly_inside(arrays.drivable, ego.corners).all(axis=-1)  # (41,)
    dac = 0.0 if offroad.any() else 1.0
    nc, collided, touched = _no_collision(ego, arrays, offroad)
    ttc, ttc_with = _time_to_collision(ego, arrays, offroad)
    st = ego.states
    failures = comfort_failures(st.accel, st.speed * st.yaw_rate, st.heading)
    comfort = 0.0 if failures else 1.0
    progress = _progress(ego, arrays)
    ep = _ego_progress(progress, nc * dac, float(scene.reference_progress))
    weighted = (WEIGHT_EP * ep + WEIGHT_TTC * ttc + WEIGHT_C * comfort) / (WEIGHT_EP + WEIGHT_TTC + WEIGHT_C)
    return PDMResult(nc=nc, dac=dac, ep=ep, ttc=ttc, comfort=comfort, score=nc * dac * weighted,
                     progress=progress, collided_with=collided, touched=touched, ttc_with=ttc_with,
                     comfort_failures=failures)


def aggregate_pdms(results: list[PDMResult]) -> dict[str, float]:
    """Dataset means of nc, dac, ep, ttc, comfort and score (the benchmark PDMS), plus n."""
    if not results:
        raise ValueError("no PDM results to aggregate")
    keys = ("nc", "dac", "ep", "ttc", "comfort", "score")
    out = {k: float(np.mean([getattr(r, k) for r in results])) for k in keys}
    out["n"] = float(len(results))
    return out
