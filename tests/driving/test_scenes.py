"""The synthetic generator: determinism, schema, coverage, expert validity, and that wrong choices cost."""
import json
import math

import numpy as np
import pytest
import shapely
import shapely.affinity

from driving import scenes
from driving.metrics import pdm_score
from driving.planner import EGO_CENTER, EGO_LENGTH, EGO_WIDTH, simulate_many
from driving.scenarios import BUILDERS
from driving.scenes import generate_samples
from driving.schema import FUTURE_TIMES, HISTORY_TIMES, Sample, SchemaError

SEED = 7


@pytest.fixture(scope="module")
def samples():
    return generate_samples(400, SEED)


def _dumps(samples):
    return [json.dumps(s.to_dict(), sort_keys=True) for s in samples]


def test_same_seed_gives_identical_json_and_other_seeds_differ():
    a, b, c = generate_samples(30, 1), generate_samples(30, 1), generate_samples(30, 2)
    assert _dumps(a) == _dumps(b)
    assert all(x != y for x, y in zip(_dumps(a), _dumps(c)))


def test_output_does_not_depend_on_workers_or_offset():
    one = generate_samples(100, 3)
    assert _dumps(generate_samples(100, 3, workers=2)) == _dumps(one)
    assert _dumps(generate_samples(10, 3, start=40)) == _dumps(one[40:50])


def test_sample_ids_are_stable_and_unique(samples):
    ids = [s.sample_id for s in samples]
    assert ids[:2] == [f"train-{SEED}-000000", f"train-{SEED}-000001"]
    assert len(set(ids)) == len(ids)
    val = generate_samples(3, SEED, split="val")
    assert [s.sample_id for s in val] == [f"val-{SEED}-00000{i}" for i in range(3)]
    assert _dumps(val) != _dumps(samples[:3])  # each split has its own stream


def test_round_trip_through_json(samples):
    for s in samples[:50]:
        again = Sample.from_dict(json.loads(json.dumps(s.to_dict())))
        assert again == s


@pytest.mark.parametrize("corrupt, field", [
    (lambda d: d["scene"]["agents"][0]["boxes"].pop(), "scene.agents[0].boxes"),
    (lambda d: d["input"].update(nav_command="Go Left"), "input.nav_command"),
    (lambda d: d["expert"].pop(), "expert"),
    (lambda d: d["scene"].pop("route"), "scene.route"),
    (lambda d: d["scene"]["drivable_area"][0][1].__setitem__(0, float("nan")), "scene.drivable_area[0][1]"),
    # every rule of driving/schema.py, each broken alone (a mutation sweep found none of these tested)
    (lambda d: d["scene"]["agents"][0].update(length=0.0), "scene.agents[0].length"),
    (lambda d: d["scene"]["agents"][0].update(width=True), "scene.agents[0].width"),
    (lambda d: d["scene"]["agents"][0].update(type="animal"), "scene.agents[0].type"),
    (lambda d: d["scene"]["traffic_lights"][0]["states"].append("red"), "scene.traffic_lights[0].states"),
    (lambda d: d["scene"]["traffic_lights"][0]["states"].__setitem__(0, "blue"), "scene.traffic_lights[0].states[0]"),
    (lambda d: d["scene"]["lanes"][0].update(polygon=d["scene"]["lanes"][0]["polygon"][:2]), "scene.lanes[0].polygon"),
    (lambda d: d["scene"].update(drivable_area=[]), "scene.drivable_area"),
    (lambda d: d["scene"].update(route=d["scene"]["route"][:1]), "scene.route"),
    (lambda d: d.update(schema_version=0), "schema_version"),
    (lambda d: d["input"].update(history=d["input"]["history"][:2]), "input.history"),
    (lambda d: d["input"].update(frames=[1]), "input.frames[0]"),
    (lambda d: d.update(meta=[]), "meta"),
])
def test_corrupted_sample_names_the_field(samples, corrupt, field):
    d = next(s for s in samples if s.scene.agents and s.scene.traffic_lights).to_dict()
    corrupt(d)
    with pytest.raises(SchemaError) as err:
        Sample.from_dict(d)
    assert err.value.field == field


def test_covers_every_situation_and_decision(samples):
    seen = {(s.meta["scenario"], s.meta["variant"]) for s in samples}
    decisions = {(s.meta["scenario"], s.meta["decision"]) for s in samples}
    assert {s.meta["scenario"] for s in samples} == set(BUILDERS)
    assert {("turn", "left"), ("turn", "right"), ("curve", "left"), ("curve", "right")} <= seen
    assert {("light", "go"), ("light", "stop"), ("crossing", "yield"), ("crossing", "proceed"),
            ("bypass", "bypass"), ("bypass", "nudge"), ("queue", "stop"), ("follow", "follow")} <= decisions
    assert any(s.meta["tradeoff"] for s in samples)
    types = {a.type for s in samples for a in s.scene.agents}
    assert types == {"vehicle", "pedestrian", "bicycle", "static"}
    roles = {a.id for s in samples for a in s.scene.agents}
    assert "follower" in roles and any(r.startswith("a") for r in roles)  # random background agents


def _heading_change(route) -> float:
    r = np.asarray(route)
    first, last = r[1] - r[0], r[-1] - r[-2]
    return math.atan2(first[0] * last[1] - first[1] * last[0], first @ last)


def test_nav_command_matches_the_route(samples):
    for s in samples:
        turn = math.degrees(_heading_change(s.scene.route))
        command = s.input.nav_command
        if command == "Turn Left":
            assert turn > 80
        elif command == "Turn Right":
            assert turn < -80
        else:
            assert abs(turn) < 50
        assert (command != "Go Straight") == (s.meta["scenario"] == "turn")


def _footprint(x, y, psi):
    c, s = math.cos(psi), math.sin(psi)
    cx, cy = x + EGO_CENTER * c, y + EGO_CENTER * s
    return shapely.Polygon([(cx + dx * c - dy * s, cy + dx * s + dy * c)
                            for dx, dy in ((EGO_LENGTH / 2, EGO_WIDTH / 2), (-EGO_LENGTH / 2, EGO_WIDTH / 2),
                                           (-EGO_LENGTH / 2, -EGO_WIDTH / 2), (EGO_LENGTH / 2, -EGO_WIDTH / 2))])


def _box(b, length, width):
    box = shapely.box(b[0] - length / 2, b[1] - width / 2, b[0] + length / 2, b[1] + width / 2)
    return shapely.affinity.rotate(box, b[2], origin=(b[0], b[1]), use_radians=True)


def test_expert_inside_drivable_area_and_collision_free(samples):
    """Checked with shapely at the logged instants (0.5 ... 4.0 s), independently of the generator."""
    for s in samples:
        road = shapely.union_all([shapely.Polygon(p) for p in s.scene.drivable_area])
        for k, pose in enumerate(s.expert, start=1):
            ego = _footprint(*pose)
            assert road.contains(ego), (s.sample_id, k)
            for agent in s.scene.agents:
                assert not ego.intersects(_box(agent.boxes[k], agent.length, agent.width)), (s.sample_id, agent.id, k)
        assert FUTURE_TIMES[-1] == 4.0


def test_history_is_consistent_with_velocity_and_acceleration(samples):
    for s in samples:
        v0, a0 = s.input.velocity[0], s.input.acceleration[0]
        assert s.input.velocity[1] == 0.0 and s.input.velocity == s.scene.ego_velocity
        xs = [p[0] for p in s.input.history]
        assert all(p[1] == 0.0 and p[2] == 0.0 for p in s.input.history)
        assert xs == sorted(xs) and xs[-1] <= 0.0
        for t, x in zip(HISTORY_TIMES, xs):
            if v0 + a0 * t >= 0:  # it was moving the whole time: x(t) = v0 t + a0 t^2 / 2
                assert x == pytest.approx(v0 * t + 0.5 * a0 * t * t, abs=2e-3)
        assert s.input.frames == []


def test_meta_tags_are_consistent(samples):
    for s in samples:
        ids = {a.id for a in s.scene.agents}
        meta = s.meta
        assert set(meta["critical"]) <= ids
        assert meta["decision"] in meta["candidates"] and meta["candidates"][meta["decision"]]["safe"]
        assert meta["tradeoff"] == (meta["alternative"] is not None)
        assert s.scene.reference_progress >= 0.0


def _constant_velocity(s):
    v = s.input.velocity[0]
    return np.array([[v * t, 0.0, 0.0] for t in FUTURE_TIMES])


def test_wrong_choices_are_penalised(samples):
    """Not braking for a stopped car or a crossing person, running a red light, or ignoring the
    road's curve / a T junction costs PDMS: the naive constant-velocity plan collides, leaves the
    road or loses progress, or (a stopped car or person beyond its 4 s reach) fails time-to-collision;
    in nearly every turn it is also more than a metre off the expert (the L2 part of the reward)."""
    def fraction(pred, bad):
        chosen = [s for s in samples if pred(s)]
        assert len(chosen) >= 5
        return np.mean([bad(pdm_score(_constant_velocity(s), s.scene)) for s in chosen])

    assert fraction(lambda s: s.meta["scenario"] == "queue" and s.meta["variant"] == "stopped",
                    lambda r: r.nc == 0.0 or r.ttc == 0.0) >= 0.8
    assert fraction(lambda s: s.meta["variant"] == "red", lambda r: r.nc <= 0.5) >= 0.8
    assert fraction(lambda s: s.meta["scenario"] == "crossing" and s.meta["variant"] == "in_lane",
                    lambda r: r.nc == 0.0 or r.ttc == 0.0) >= 0.8
    tee = [s for s in samples if s.meta["scenario"] == "turn" and s.meta["road"]["tee"]]
    drops = [pdm_score(_constant_velocity(s), s.scene).score < pdm_score(s.expert, s.scene).score - 0.1 for s in tee]
    assert len(tee) >= 5 and np.mean(drops) >= 0.7  # off the road or far less progress along the route
    assert fraction(lambda s: s.meta["scenario"] == "curve" and s.meta["road"]["radius"] < 60,
                    lambda r: r.dac == 0.0) >= 0.8
    turns = [s for s in samples if s.meta["scenario"] == "turn"]
    l2 = [np.linalg.norm(_constant_velocity(s)[:, :2] - np.asarray(s.expert)[:, :2], axis=1).mean() for s in turns]
    assert np.mean(np.array(l2) > 1.0) >= 0.9


def test_tradeoff_alternatives_are_worse():
    """Where two actions are reasonable the rejected one scores lower: unsafe alternatives lose
    PDMS, cautious alternatives lose progress."""
    worse, total = 0, 0
    for i in range(260):
        draft = scenes._draft(SEED, "train", i, 0)
        if not draft.sit.tradeoff:
            continue
        roll = simulate_many([draft.problem])[0]
        sample = scenes._finish(draft, roll, SEED, "train")
        if sample is None:
            continue
        actions = [c.action for c in draft.sit.candidates]
        alt = actions.index(sample.meta["alternative"])
        expert = pdm_score(sample.expert, sample.scene)
        other = pdm_score(draft.frame.poses(roll.poses(alt)), sample.scene)
        total += 1
        worse += other.score < expert.score - 1e-6 or other.progress < expert.progress - 1.0
    assert total >= 8
    assert worse / total >= 0.8
