"""ST-P3 open-loop metrics (SPEC 2.1) on hand-built samples."""
from __future__ import annotations

import numpy as np
import pytest

from driving.metrics import aggregate_open_loop, open_loop
from driving.schema import AGENT_STEPS, Agent
from handmade import road_scene, sample_for, straight_poses


def box_agent(name, where: dict[int, tuple[float, float]], length=1.0, width=1.0, psi=0.0) -> Agent:
    """An agent parked far away except at the logged steps in `where` (index -> (x, y))."""
    boxes = [[500.0, 500.0, psi] for _ in range(AGENT_STEPS)]
    for k, (x, y) in where.items():
        boxes[k] = [x, y, psi]
    return Agent(id=name, type="vehicle", length=length, width=width, boxes=boxes)


def test_constant_one_metre_offset():
    expert = straight_poses(8.0)
    pred = expert.copy()
    pred[:, 1] += 1.0
    r = open_loop(pred, sample_for(road_scene(), expert))
    assert r.l2 == pytest.approx({1: 1.0, 2: 1.0, 3: 1.0})
    assert r.collision == {1: 0.0, 2: 0.0, 3: 0.0}


def test_l2_averages_every_step_up_to_the_horizon():
    expert = straight_poses(8.0)
    pred = expert.copy()
    pred[:, 0] += 0.1 * np.arange(1, 9)  # errors 0.1, 0.2, ..., 0.8
    r = open_loop(pred, sample_for(road_scene(), expert))
    assert r.l2[1] == pytest.approx(0.15)  # mean(0.1, 0.2)
    assert r.l2[2] == pytest.approx(0.25)  # mean(0.1 .. 0.4)
    assert r.l2[3] == pytest.approx(0.35)  # mean(0.1 .. 0.6); points 7, 8 (3.5, 4 s) never count


def test_collision_rate_is_the_mean_over_steps_up_to_the_horizon():
    expert = straight_poses(8.0)
    pred = expert.copy()
    pred[:, 1] += 3.0  # the prediction runs 3 m left of the expert
    # At 2.0 s (point 4, logged index 4) an agent sits on the predicted point only.
    agent = box_agent("a", {4: (pred[3, 0] + 0.5, 3.0)})
    r = open_loop(pred, sample_for(road_scene([agent]), expert))
    np.testing.assert_array_equal(r.collides, [False, False, False, True, False, False])
    assert r.collision == pytest.approx({1: 0.0, 2: 0.25, 3: 1 / 6})


def test_steps_where_the_ground_truth_collides_are_excluded():
    expert = straight_poses(8.0)
    agent = box_agent("a", {2: (expert[1, 0], 0.0)})  # on the expert point at 1.0 s
    r = open_loop(expert + [0.3, 0.0, 0.0], sample_for(road_scene([agent]), expert))
    assert r.gt_collides[1] and not r.collides.any()
    assert r.collision == {1: 0.0, 2: 0.0, 3: 0.0}


def test_excluded_steps_stay_in_the_denominator():
    # SPEC 2.1: a step where the ground truth collides leaves the numerator, not the denominator.
    expert = straight_poses(8.0)
    pred = expert.copy()
    pred[:, 1] += 3.0
    on_expert = box_agent("gt", {2: (expert[1, 0], 0.0)})  # on the expert point at 1.0 s
    on_pred = box_agent("pred", {4: (pred[3, 0] + 0.5, 3.0)})  # on the predicted point at 2.0 s
    r = open_loop(pred, sample_for(road_scene([on_expert, on_pred]), expert))
    np.testing.assert_array_equal(r.gt_collides, [False, True, False, False, False, False])
    np.testing.assert_array_equal(r.collides, [False, False, False, True, False, False])
    assert r.collision == pytest.approx({1: 0.0, 2: 1 / 4, 3: 1 / 6})  # not 1/3 and 1/5
    agg = aggregate_open_loop([r])
    assert agg["col_2s"] == pytest.approx(25.0) and agg["col_3s"] == pytest.approx(100 / 6)  # percent
    assert agg["col_avg"] == pytest.approx((0.0 + 25.0 + 100 / 6) / 3)


def test_ego_box_is_4084_by_185_centred_half_a_metre_ahead():
    # SPEC 2.1's box, its edges found by agents of 0.5 m x 0.5 m (half size 0.25) placed just
    # inside and just outside each: 2.042 + 0.5 + 0.25 ahead, 2.042 - 0.5 + 0.25 behind, 0.925 + 0.25 aside.
    expert = straight_poses(8.0)
    px, py = expert[0, 0] + 10.0, 20.0
    pred = expert.copy()
    pred[0] = [px, py, 0.0]

    def hits(dx, dy):
        agent = box_agent("a", {1: (px + dx, py + dy)}, length=0.5, width=0.5)
        return bool(open_loop(pred, sample_for(road_scene([agent]), expert)).collides[0])

    for inside, outside in ((2.77, 2.81), (-1.77, -1.81)):
        assert hits(inside, 0.0) and not hits(outside, 0.0), (inside, outside)
    for side in (1.0, -1.0):
        assert hits(0.0, 1.15 * side) and not hits(0.0, 1.20 * side)


def test_ego_box_is_translated_not_rotated():
    # Box 4.084 x 1.85 centred 0.5 m ahead of the point, axes fixed to the t = 0 frame. A small
    # agent 1.8 m ahead of the point touches it; one 1.8 m to the side does not (half width 0.925
    # + 0.25 < 1.8), whatever heading the prediction writes.
    expert = straight_poses(8.0)
    px, py = expert[0, 0] + 10.0, 20.0
    pred = expert.copy()
    pred[0] = [px, py, np.pi / 2]
    ahead = box_agent("ahead", {1: (px + 1.8 + 0.5, py)}, length=0.5, width=0.5)
    side = box_agent("side", {1: (px, py + 1.8)}, length=0.5, width=0.5)
    assert open_loop(pred, sample_for(road_scene([ahead]), expert)).collides[0]
    assert not open_loop(pred, sample_for(road_scene([side]), expert)).collides[0]


def test_aggregate_means_and_percent():
    expert = straight_poses(8.0)
    sample = sample_for(road_scene(), expert)
    off1, off3 = expert.copy(), expert.copy()
    off1[:, 1] += 1.0
    off3[:, 1] += 3.0
    agg = aggregate_open_loop([open_loop(off1, sample), open_loop(off3, sample)])
    assert agg["l2_1s"] == pytest.approx(2.0) and agg["l2_avg"] == pytest.approx(2.0)
    growing = expert.copy()
    growing[:, 0] += 0.1 * np.arange(1, 9)  # L2 0.15 / 0.25 / 0.35 at 1 / 2 / 3 s
    rising = aggregate_open_loop([open_loop(growing, sample)])
    assert rising["l2_avg"] == pytest.approx((0.15 + 0.25 + 0.35) / 3)  # the mean of the horizons
    assert agg["col_avg"] == 0.0 and agg["n"] == 2.0
    with pytest.raises(ValueError):
        aggregate_open_loop([])


def test_rejects_too_few_points():
    expert = straight_poses(8.0)
    with pytest.raises(ValueError):
        open_loop(expert[:5], sample_for(road_scene(), expert))
