"""Prompt rendering: required lines, number formats, perception summary, size, no target leak."""
import dataclasses
import math
import re

import numpy as np
import pytest

from driving.prompts import render_prompt, route_shape
from driving.scenes import generate_samples
from driving.schema import TrafficLight


@pytest.fixture(scope="module")
def samples():
    return generate_samples(150, 11)


def test_prompt_states_the_input(samples):
    for s in samples:
        text = render_prompt(s)
        assert text.startswith(s.input.instruction)
        assert "x forward, y left" in text
        assert f"Command: {s.input.nav_command}." in text
        assert f"Speed ({s.input.velocity[0]:.1f},{s.input.velocity[1]:.1f}) m/s" in text.replace("-0.0", "0.0")
        hist = " ".join(f"({p[0]:.1f},{p[1]:.1f})" for p in s.input.history).replace("-0.0,", "0.0,")
        assert hist in text.replace("(-0.0,", "(0.0,")
        assert f"limit {s.scene.speed_limit:.1f} m/s" in text


def test_prompt_is_compact_and_never_shows_the_target(samples):
    lengths = []
    for s in samples:
        text = render_prompt(s)
        lengths.append(len(text))
        final = s.expert[-1]
        assert f"({final[0]:.2f}, {final[1]:.2f}" not in text
        assert not any(tag in text for tag in ("decision", "tradeoff", "critical", "variant", "candidates"))
    assert max(lengths) <= 800, "about 200 tokens of ~4 characters"
    assert np.mean(lengths) < 600


def test_agents_are_listed_with_ego_frame_position_and_velocity(samples):
    s = next(s for s in samples if s.meta["scenario"] == "follow")
    lead = next(a for a in s.scene.agents if a.id == "lead")
    vx = (lead.boxes[1][0] - lead.boxes[0][0]) / 0.5
    vy = (lead.boxes[1][1] - lead.boxes[0][1]) / 0.5
    expected = f"car ({lead.boxes[0][0]:.1f},{lead.boxes[0][1]:.1f}) v({vx:.1f},{vy:.1f})".replace("-0.0", "0.0")
    assert expected in render_prompt(s).replace("-0.0", "0.0")
    listed = re.findall(r"(car|ped|bike|obj) \(", render_prompt(s))
    assert 1 <= len(listed) <= 6


def test_route_light_junction_and_crosswalk_lines(samples):
    turn = next(s for s in samples if s.input.nav_command == "Turn Right")
    assert re.search(r"Route: turns right (8\d|9\d) deg from x=", render_prompt(turn))
    assert "Junction: crossing road x=" in render_prompt(turn)
    red = next(s for s in samples if s.meta["variant"] == "red")
    assert "Light: red, stop line x=" in render_prompt(red)
    yellow = dataclasses.replace(red.scene.traffic_lights[0], states=["yellow"] * 5 + ["red"] * 6)
    scene = dataclasses.replace(red.scene, traffic_lights=[yellow])
    assert "Light: yellow, red in 2.5 s" in render_prompt(dataclasses.replace(red, scene=scene))
    walk = next(s for s in samples if s.meta["crosswalks"])
    assert "Crosswalk: x=" in render_prompt(walk)
    free = next(s for s in samples if s.meta["scenario"] == "free")
    assert "Route: straight ahead." in render_prompt(free) and "Light" not in render_prompt(free)
    assert isinstance(red.scene.traffic_lights[0], TrafficLight)


def test_frames_are_listed_when_present(samples):
    s = samples[0]
    with_frames = dataclasses.replace(s, input=dataclasses.replace(s.input, frames=["f0.jpg", "f1.jpg"]))
    assert "Frames: f0.jpg, f1.jpg." in render_prompt(with_frames)
    assert "Frames" not in render_prompt(s)


def test_route_shape_of_an_arc():
    radius, angle = 30.0, math.radians(40)
    t = np.linspace(0, angle, 60)
    arc = np.stack([10 + radius * np.sin(t), radius * (1 - np.cos(t))], axis=-1)
    route = np.concatenate([[[-5.0, 0.0], [0.0, 0.0]], arc, arc[-1:] + [[20 * math.cos(angle), 20 * math.sin(angle)]]])
    shape = route_shape(route)
    assert shape["angle"] == pytest.approx(angle, abs=0.02)
    assert shape["radius"] == pytest.approx(radius, rel=0.05)
    assert shape["bend_x"] == pytest.approx(10 + radius * math.sin(math.radians(3)), abs=1.0)
    straight = route_shape([[-5.0, 0.0], [80.0, 0.0]])
    assert straight["angle"] == 0.0 and straight["bend_x"] is None


def _agents_listed(sample, agents) -> list[str]:
    text = render_prompt(dataclasses.replace(sample, scene=dataclasses.replace(sample.scene, agents=agents)))
    line = next(part for part in text.split("\n") if part.startswith("Agents:"))
    return re.findall(r"\((-?[\d.]+),(-?[\d.]+)\) v", line)


def test_agents_listed_are_the_six_first_of_the_box_road_users_first_then_by_distance(samples):
    """DATA.md: up to six agents within x in [-12, 90] m and |y| <= 20 m, road users on or heading
    onto the road first, then by distance."""
    from tests.driving.handmade import moving_agent, parked

    base = samples[0]
    nine = [parked(f"c{i}", 10.0 * i, 0.0) for i in range(9, 0, -1)]
    assert _agents_listed(base, nine) == [(f"{10.0 * i:.1f}", "0.0") for i in range(1, 7)]
    edges = [parked("behind", -13.0, 0.0), parked("far", 91.0, 0.0), parked("wide", 5.0, 21.0),
             parked("in", -11.0, 0.0)]
    assert _agents_listed(base, edges) == [("-11.0", "0.0")]
    roadside = [parked("cone", 10.0, 15.0, kind="static"), parked("car", 60.0, 0.0)]
    assert _agents_listed(base, roadside) == [("60.0", "0.0"), ("10.0", "15.0")]  # the road user first
    merging = [moving_agent("away", 30.0, -8.0, 0.0, vy=-1.0), moving_agent("onto", 30.0, 8.0, 0.0, vy=-1.0)]
    assert _agents_listed(base, merging) == [("30.0", "8.0"), ("30.0", "-8.0")]  # heading onto the road first


def test_the_prompt_gives_acceleration_as_x_then_y_the_crosswalk_extent_and_a_near_lane_only(samples):
    s = samples[0]
    moved = dataclasses.replace(s, input=dataclasses.replace(s.input, acceleration=[1.5, -0.5]))
    assert "accel (1.5,-0.5) m/s2." in render_prompt(moved)
    walk = next(w for w in samples if w.meta["crosswalks"])
    xs = np.asarray(walk.meta["crosswalks"][0])[:, 0]
    assert f"Crosswalk: x={xs.min():.1f}-{xs.max():.1f}." in render_prompt(walk)
    assert xs.max() > xs.min()
    from driving.schema import Lane

    far = Lane("far", [[-50, 2.0], [150, 2.0], [150, 5.0], [-50, 5.0]], [[-50, 3.5], [150, 3.5]])
    near = Lane("near", [[-50, -1.0], [150, -1.0], [150, 3.0], [-50, 3.0]], [[-50, 1.0], [150, 1.0]])
    only = lambda lanes: render_prompt(dataclasses.replace(s, scene=dataclasses.replace(s.scene, lanes=lanes)))  # noqa: E731
    assert "lane centre" not in only([far])  # 3.5 m away: not the ego's lane (within 2.5 m)
    assert "lane centre y=1.0" in only([far, near])
