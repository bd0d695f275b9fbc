"""PDM score (SPEC 2.2) on scenes built by hand; expected values are worked out in the comments."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.signal import savgol_filter

from driving.metrics import pdm_score
from driving.metrics.comfort import comfort_failures, comfort_signals, savgol_matrix
from driving.metrics.pdms import simulate_in_scene
from driving.metrics.scene_data import clear_cache, scene_arrays
from driving.metrics.tracker import initial_steering, reference_states, simulate
from handmade import T, arc_poses, light, moving_agent, parked, road_scene, straight_poses


def weighted(ep, ttc, c):
    return (5 * ep + 5 * ttc + 2 * c) / 12


def test_free_driving_scores_one():
    # The reference planner gets less far (35 m) than the ego's 40 m, so EP = own / max(own, 35) is 1
    # exactly. With a reference of exactly 40 m, EP would hang on the last bit of the route projection
    # (39.99999999999999 m on an AMD EPYC, 40.0 elsewhere).
    r = pdm_score(straight_poses(10.0), road_scene(reference_progress=35.0))
    assert (r.nc, r.dac, r.ep, r.ttc, r.comfort, r.score) == (1, 1, 1, 1, 1, 1)
    assert r.progress == pytest.approx(40.0, abs=0.05)  # 10 m/s for 4 s


def test_leaving_the_drivable_area_gives_dac_zero():
    poses = straight_poses(10.0)
    poses[:, 1] = -0.4 * T**2  # 6.4 m to the right by 4 s; the road ends at y = -1.75
    r = pdm_score(poses, road_scene())
    assert r.dac == 0.0 and r.score == 0.0 and r.ep == 0.0
    assert r.nc == 1.0
    edge = straight_poses(10.0)
    edge[:, 1] = -1.2 * (T / 4) ** 2  # 1.2 m right by 4 s: only the right-hand corners leave the road
    assert pdm_score(edge, road_scene()).dac == 0.0  # all four corners must stay inside


def test_hitting_a_stopped_car_ahead_gives_nc_zero():
    r = pdm_score(straight_poses(10.0), road_scene([parked("car", 25.0, 0.0)]))
    assert r.nc == 0.0 and r.collided_with == "car" and r.score == 0.0


def test_hitting_a_cone_gives_nc_half_and_halves_progress():
    cone = parked("cone", 25.0, 0.0, kind="static", length=0.5, width=0.5)
    r = pdm_score(straight_poses(10.0), road_scene([cone], reference_progress=40.0))
    assert r.nc == 0.5 and r.collided_with == "cone"
    # EP = 40 m * NC / max(40 * 0.5, 40) = 0.5; the cone is ahead, so TTC = 0; comfortable.
    assert r.ep == pytest.approx(0.5, abs=2e-3) and r.ttc == 0.0 and r.comfort == 1.0
    assert r.score == pytest.approx(0.5 * weighted(0.5, 0, 1), abs=1e-3)
    # EP divides the NC-weighted progress by the larger of it and the reference's: 20 / max(20, 30)
    shorter = pdm_score(straight_poses(10.0), road_scene([cone], reference_progress=30.0))
    assert shorter.nc == 0.5 and shorter.ep == pytest.approx(20.0 / 30.0, abs=3e-3)


def test_rear_ended_while_stopped_is_not_at_fault():
    follower = moving_agent("rear", -20.0, 0.0, 8.0)  # reaches the ego's rear bumper at about 2 s
    scene = road_scene([follower], v0=0.0, reference_progress=0.0)
    assert scene_arrays(scene).x[0, 25] == pytest.approx(0.0)  # it drives through the ego at 2.5 s
    r = pdm_score(np.zeros((8, 3)), scene)
    assert r.touched == ("rear",)
    assert r.nc == 1.0 and r.ttc == 1.0 and r.dac == 1.0
    assert r.ep == 1.0 and r.score == 1.0  # both progresses below 5 m


def test_ep_below_5_m_is_zero_where_nc_times_dac_is_zero_as_navsims_scorer_gives():
    """SPEC 2.2 sums EP up as "1 if both are below 5 m"; NAVSIM v1.1's scorer, which SPEC 2.2 says
    to follow, gives 0 there to a proposal whose NC x DAC is 0 (PDMScorer._aggregate_scores), and
    so does this one (a review read SPEC's line alone; a second one checked NAVSIM's source). A car
    parked 8 m ahead (its rear 5.75 m) of an ego at 1 m/s, whose front (4.05 m) reaches it at
    about 1.7 s: own progress 4 m x NC 0 = 0 m, reference 2 m. The PDMS is 0 either way."""
    r = pdm_score(straight_poses(1.0), road_scene([parked("car", 8.0, 0.0)], v0=1.0, reference_progress=2.0))
    assert (r.nc, r.dac) == (0.0, 1.0) and r.progress == pytest.approx(4.0, abs=0.05)
    assert r.ep == 0.0 and r.score == 0.0
    clear = pdm_score(straight_poses(1.0), road_scene(v0=1.0, reference_progress=2.0))  # the same drive, no car
    assert (clear.nc, clear.dac, clear.ep) == (1.0, 1.0, 1.0)  # 4 m and 2 m: both below 5 m


def test_running_into_a_slower_car_ahead_is_at_fault():
    # SPEC 2.2: at fault where the ego's front bumper hits the agent, which here is moving (3 m/s,
    # 20 m ahead in the ego lane), so neither "stopped" nor "lateral" decides it.
    r = pdm_score(straight_poses(10.0), road_scene([moving_agent("slow", 20.0, 0.0, 3.0)]))
    assert r.touched == ("slow",) and r.nc == 0.0 and r.collided_with == "slow" and r.score == 0.0


def test_a_stopped_ego_is_never_at_fault_and_takes_no_ttc():
    # An oncoming car drives through a standing ego: not at fault (ego not moving, SPEC 2.2), and
    # TTC is not evaluated below 0.005 m/s (docs/METRICS.md), so both stay 1.
    scene = road_scene([moving_agent("onc", 30.0, 0.0, -10.0)], v0=0.0, reference_progress=0.0)
    r = pdm_score(np.zeros((8, 3)), scene)
    assert r.touched == ("onc",) and (r.nc, r.ttc) == (1.0, 1.0) and r.collided_with is None


def test_in_lane_ttc_ignores_an_agent_that_is_not_ahead():
    # An agent from the left lane, beside and slightly behind the ego's front, drifts in and touches
    # it: not at fault (lateral, ego in its lane) and, the ego being inside its lane, not a TTC case
    # either: only agents ahead (bearing under 30 degrees) count there (SPEC 2.2).
    r = pdm_score(straight_poses(10.0), road_scene([moving_agent("side", -1.0, 3.6, 8.0, vy=-2.0)]))
    assert r.touched == ("side",) and (r.nc, r.ttc) == (1.0, 1.0) and r.ttc_with is None


def test_rear_ended_while_moving_is_not_at_fault():
    follower = moving_agent("rear", -12.0, 0.0, 12.0)  # 12 m/s from behind; the ego drives 3 m/s
    r = pdm_score(straight_poses(3.0), road_scene([follower], v0=3.0, reference_progress=12.0))
    assert r.touched == ("rear",)
    assert r.nc == 1.0 and r.ttc == 1.0


def test_lateral_hit_is_at_fault_only_across_lanes():
    # The ego drives 10 m/s; an agent alongside (centres level) at the same speed.
    beside_x0 = 1.461
    squeeze = moving_agent("side", beside_x0, 3.5, 10.0, vy=-0.9)  # drifts into the ego lane
    r = pdm_score(straight_poses(10.0), road_scene([squeeze]))
    assert r.touched == ("side",)
    assert r.nc == 1.0  # lateral hit, ego inside its own lane: the agent's fault
    straight = moving_agent("side", beside_x0, 3.5, 10.0)
    poses = straight_poses(10.0)
    poses[:, 1] = 0.1 * T**2  # the ego drifts left, across the lane line, into the agent's side
    r = pdm_score(poses, road_scene([straight]))
    assert r.nc == 0.0 and r.collided_with == "side"


def test_violent_braking_is_uncomfortable():
    r = pdm_score(straight_poses(12.0, accel=-9.0), road_scene(v0=12.0))
    assert r.comfort == 0.0 and "lon_accel" in r.comfort_failures
    assert r.nc == 1.0 and r.dac == 1.0
    gentle = pdm_score(straight_poses(12.0, accel=-2.0), road_scene(v0=12.0, a0=-2.0))
    assert gentle.comfort == 1.0


def test_standing_still_while_the_expert_moves_gives_ep_near_zero():
    r = pdm_score(np.zeros((8, 3)), road_scene(v0=0.0, reference_progress=30.0))
    assert r.ep < 0.02 and r.nc == 1.0 and r.dac == 1.0
    assert r.score == pytest.approx(weighted(r.ep, 1, 1))


def test_ttc_fires_when_closing_in_on_a_stopped_car_without_hitting_it():
    # 10 m/s for 1 s, then 3.5 m/s^2 braking: rear axle stops at 10 + 14.3 = 24.3 m, the front
    # bumper at 24.3 + 1.461 + 2.588 = 28.3 m, 0.9 m short of the car's rear (31.5 - 2.25 = 29.25 m).
    t = T
    s = np.where(t <= 1.0, 10 * t, 10 + 10 * (t - 1) - 1.75 * (t - 1) ** 2)
    s = np.where(t - 1 >= 10 / 3.5, 10 + 100 / 7.0, s)
    poses = np.stack([s, np.zeros(8), np.zeros(8)], axis=1)
    r = pdm_score(poses, road_scene([parked("car", 31.5, 0.0)]))
    assert r.nc == 1.0 and r.touched == () and r.ttc == 0.0 and r.ttc_with == "car"
    far = pdm_score(poses, road_scene([parked("car", 45.0, 0.0)]))
    assert far.ttc == 1.0


def test_red_light_stop_line_acts_as_a_static_obstacle():
    red = road_scene(lights=[light(20.0, ["red"] * 11)])
    run = pdm_score(straight_poses(10.0), red)
    assert run.nc == 0.5 and run.collided_with == "red_light:tl" and run.ttc == 1.0
    stop = pdm_score(straight_poses(10.0, accel=-100 / (2 * 14.0)), red)  # rear axle stops at 14 m
    assert stop.nc == 1.0
    green = pdm_score(straight_poses(10.0), road_scene(lights=[light(20.0, ["green"] * 11)]))
    assert green.nc == 1.0
    turns_green = pdm_score(straight_poses(10.0), road_scene(lights=[light(20.0, ["red"] * 2 + ["green"] * 9)]))
    assert turns_green.nc == 1.0  # the line is reached after 1 s, when the light is green


def test_stop_line_under_the_ego_at_start_is_ignored():
    r = pdm_score(straight_poses(5.0), road_scene(lights=[light(2.0, ["red"] * 11)], v0=5.0))
    assert r.nc == 1.0
    ahead = pdm_score(straight_poses(5.0), road_scene(lights=[light(10.0, ["red"] * 11)], v0=5.0))
    assert ahead.nc == 0.5  # the same light, 8 m further ahead, is crossed
    # on the line at t = 0 while yellow or green, creeping over it as it turns red: the same (before, NC 0.5,
    # harder on the ego than a line already red under it)
    for states in (["yellow"] * 2 + ["red"] * 9, ["green", "yellow"] + ["red"] * 9):
        creeping = pdm_score(straight_poses(1.0), road_scene(lights=[light(2.0, states)], v0=1.0))
        assert creeping.nc == 1.0 and creeping.collided_with is None, states
    crossed = pdm_score(straight_poses(5.0), road_scene(lights=[light(10.0, ["green"] * 2 + ["red"] * 9)], v0=5.0))
    assert crossed.nc == 0.5  # a line ahead at t = 0 that is red when reached still counts


def test_invalid_poses_score_zero_without_raising():
    for bad in (np.full((8, 3), np.nan), np.full((8, 3), 1e6)):
        r = pdm_score(bad, road_scene())
        assert r.score == 0.0 and r.dac == 0.0
    with pytest.raises(ValueError):
        pdm_score(np.zeros((6, 3)), road_scene())


def test_feasible_references_are_tracked_within_a_small_error():
    for v0, accel, radius in [(10, 0, None), (5, 1.5, None), (12, -2.5, None), (8, 0, 30), (5, 0, 12), (4, 1, 20)]:
        if radius is None:
            poses, ay = straight_poses(v0, accel), 0.0
        else:
            s = v0 * T + 0.5 * accel * T**2
            th = s / radius
            poses, ay = np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), th], axis=1), v0**2 / radius
        st = simulate(poses, v0, accel, initial_steering(v0, ay))
        err = np.hypot(st.x[5::5] - poses[:, 0], st.y[5::5] - poses[:, 1])
        assert err.max() < 0.25, (v0, accel, radius, err)
        assert np.abs(st.heading[5::5] - poses[:, 2]).max() < 0.03


def test_tracker_follows_positions_when_planned_headings_disagree():
    poses = arc_poses(8.0, 30.0)
    flat = poses.copy()
    flat[:, 2] = 0.0  # headings written as zero while the positions turn
    np.testing.assert_allclose(reference_states(flat), reference_states(poses), atol=0.02)


def test_comfort_signals_equal_scipy_savgol():
    rng = np.random.default_rng(3)
    ax, ay, psi = rng.normal(size=41), rng.normal(size=41), np.cumsum(rng.normal(size=41)) * 0.05
    s = comfort_signals(ax, ay, psi)
    np.testing.assert_allclose(s["lon_accel"], savgol_filter(ax, 41, 2), atol=1e-7)
    smoothed = savgol_filter(np.hypot(ax, ay), 8, 2)
    np.testing.assert_allclose(s["jerk"], savgol_filter(smoothed, 41, 2, deriv=1, delta=0.1), atol=1e-6)
    np.testing.assert_allclose(s["yaw_rate"], savgol_filter(psi, 5, 2, deriv=1, delta=0.1), atol=1e-7)
    np.testing.assert_allclose(s["yaw_accel"], savgol_filter(psi, 5, 3, deriv=2, delta=0.1), atol=1e-6)


@pytest.mark.parametrize("window, order, deriv",
                         [(41, 2, 0), (8, 2, 0), (41, 2, 1), (5, 2, 1), (5, 3, 2), (6, 2, 1), (7, 3, 1)])
def test_savgol_matrices_equal_scipy(window, order, deriv):
    expected = savgol_filter(np.eye(41), window, order, deriv=deriv, delta=0.1, axis=0)
    np.testing.assert_allclose(savgol_matrix(window, order, deriv), expected, atol=1e-10)


_t = 0.1 * np.arange(41)
_0 = np.zeros(41)


@pytest.mark.parametrize("lon, lat, heading, failures", [
    (np.full(41, 2.39), _0, _0, ()), (np.full(41, 2.41), _0, _0, ("lon_accel",)),
    (np.full(41, -4.04), _0, _0, ()), (np.full(41, -4.06), _0, _0, ("lon_accel",)),
    (_0, np.full(41, 4.88), _0, ()), (_0, np.full(41, -4.90), _0, ("lat_accel",)),
    ((_t - 2) ** 2 - 2, _0, _0, ()),  # longitudinal jerk up to 4.05
    (1.05 * (_t - 2) ** 2 - 2, _0, _0, ("lon_jerk",)),  # up to 4.25, its acceleration within bounds
    (_0, 2.0 * (_t - 2) ** 2, _0, ("lat_accel",)),  # jerk (of the magnitude) up to 8.10
    (_0, 2.5 * (_t - 2) ** 2, _0, ("lat_accel", "jerk")),  # up to 10.1
    (_0, _0, 0.94 * _t, ()), (_0, _0, 0.96 * _t, ("yaw_rate",)),
    (_0, _0, 0.04 * np.sin(2 * np.pi * _t / 1.2), ()),  # yaw acceleration up to about 1.4
    (_0, _0, 0.1 * np.sin(2 * np.pi * _t / 1.2), ("yaw_accel",)),  # up to 3.5, yaw rate 0.65
])
def test_each_comfort_bound_on_its_own(lon, lat, heading, failures):
    """SPEC 2.2's six bounds, each met just inside and failed just outside with the others met:
    (-4.05, 2.40) longitudinal, 4.89 lateral, 8.37 jerk, 4.13 longitudinal jerk, 0.95 yaw rate,
    1.93 yaw acceleration."""
    assert comfort_failures(lon, lat, heading) == failures


def test_sharp_turn_is_uncomfortable_on_yaw_rate():
    r = pdm_score(arc_poses(8.0, 7.0), road_scene(v0=8.0))  # yaw rate 8 / 7 = 1.14 rad/s > 0.95
    assert r.comfort == 0.0 and "yaw_rate" in r.comfort_failures


def test_agents_are_interpolated_to_tenths_of_a_second():
    arrays = scene_arrays(road_scene([moving_agent("a", 0.0, 0.0, 4.0)]))
    np.testing.assert_allclose(arrays.x[0, :6], [0.0, 0.4, 0.8, 1.2, 1.6, 2.0])
    assert arrays.x.shape == (1, 51) and arrays.speed[0, 7] == pytest.approx(4.0)


def test_scene_cache_is_per_object():
    a, b = road_scene(), road_scene()
    assert scene_arrays(a) is scene_arrays(a)
    assert scene_arrays(a) is not scene_arrays(b)
    first = scene_arrays(a)
    clear_cache()
    assert scene_arrays(a) is not first


def test_same_inputs_same_score():
    scene = road_scene([parked("car", 60.0, 0.0), moving_agent("b", 10.0, 3.5, 9.0)])
    poses = arc_poses(10.0, 200.0)
    assert pdm_score(poses, scene) == pdm_score(poses.copy(), scene)
    st = simulate_in_scene(poses, scene)
    assert len(st.x) == 41


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, (8, 3), elements=st.floats(-1e4, 1e4, allow_nan=False)),
       st.floats(0.0, 30.0), st.floats(-5.0, 5.0))
def test_any_finite_poses_score_in_range_without_raising(poses, v0, a0):
    scene = road_scene([parked("car", 30.0, 0.0), moving_agent("b", 5.0, 3.5, 8.0)], v0=v0, a0=a0)
    r = pdm_score(poses, scene)
    for value in (r.nc, r.dac, r.ep, r.ttc, r.comfort, r.score):
        assert 0.0 <= value <= 1.0
    assert r.score == pytest.approx(r.nc * r.dac * weighted(r.ep, r.ttc, r.comfort))
