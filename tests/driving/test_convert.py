"""The converter interface: a global-frame record maps back onto the sample it was made from."""
import math

import numpy as np
import pytest

from driving.convert import FIELD_MAP, GlobalRecordConverter, SampleConverter, agent_type, command_from_future
from driving.scenes import generate_samples
from driving.schema import SchemaError

POSE = (1250.0, -310.0, 2.3)  # the ego's global pose used to build records


def _to_global(points, with_heading=False):
    x0, y0, th = POSE
    p = np.asarray(points, dtype=float)
    c, s = math.cos(th), math.sin(th)
    out = np.stack([x0 + c * p[:, 0] - s * p[:, 1], y0 + s * p[:, 0] + c * p[:, 1]], axis=-1)
    if with_heading:
        out = np.concatenate([out, (p[:, 2:3] + th)], axis=-1)
    return out.tolist()


def _record(sample, **extra):
    sc = sample.scene
    record = {
        "token": sample.sample_id,
        "ego": {"x": POSE[0], "y": POSE[1], "heading": POSE[2], "vx": sample.input.velocity[0],
                "vy": sample.input.velocity[1], "ax": sample.input.acceleration[0], "ay": sample.input.acceleration[1]},
        "history": _to_global(sample.input.history, True),
        "future": _to_global(sample.expert, True),
        "command": sample.input.nav_command,
        "frames": ["cam/f0.jpg", "cam/f1.jpg", "cam/f2.jpg", "cam/f3.jpg"],
        "agents": [{"id": a.id, "type": {"vehicle": "vehicle.car", "pedestrian": "human.pedestrian.adult",
                                         "bicycle": "vehicle.bicycle", "static": "movable_object.trafficcone"}[a.type],
                    "length": a.length, "width": a.width, "boxes": _to_global(a.boxes, True)} for a in sc.agents],
        "drivable_area": [_to_global(p) for p in sc.drivable_area],
        "lanes": [{"id": lane.id, "polygon": _to_global(lane.polygon), "centerline": _to_global(lane.centerline)}
                  for lane in sc.lanes],
        "route": _to_global(sc.route),
        "traffic_lights": [{"id": t.id, "stop_line": _to_global(t.stop_line), "states": t.states}
                           for t in sc.traffic_lights],
        "speed_limit": sc.speed_limit,
        "reference_progress": sc.reference_progress,
    }
    record.update(extra)
    return record


@pytest.fixture(scope="module")
def samples():
    return generate_samples(24, 8)


def test_global_record_converts_back_to_the_sample(samples):
    converter: SampleConverter = GlobalRecordConverter()
    for s in samples:
        got = converter.convert(_record(s))
        assert got.sample_id == s.sample_id and got.input.nav_command == s.input.nav_command
        assert got.input.frames == ["cam/f0.jpg", "cam/f1.jpg", "cam/f2.jpg", "cam/f3.jpg"]
        np.testing.assert_allclose(got.expert, s.expert, atol=1e-6)
        np.testing.assert_allclose(got.input.history, s.input.history, atol=1e-6)
        np.testing.assert_allclose(got.scene.route, s.scene.route, atol=1e-6)
        for a, b in zip(got.scene.agents, s.scene.agents):
            assert (a.id, a.type) == (b.id, b.type)
            np.testing.assert_allclose(np.asarray(a.boxes)[:, :2], np.asarray(b.boxes)[:, :2], atol=1e-6)
            dpsi = np.angle(np.exp(1j * (np.asarray(a.boxes)[:, 2] - np.asarray(b.boxes)[:, 2])))
            np.testing.assert_allclose(dpsi, 0.0, atol=1e-9)
        for p, q in zip(got.scene.drivable_area, s.scene.drivable_area):
            np.testing.assert_allclose(p, q, atol=1e-6)
        assert [t.states for t in got.scene.traffic_lights] == [t.states for t in s.scene.traffic_lights]
        assert got.scene.reference_progress == s.scene.reference_progress
        # every other part too: lanes and stop lines into the ego frame, the ego's motion, sizes, limit
        for a, b in zip(got.scene.lanes, s.scene.lanes, strict=True):
            np.testing.assert_allclose(a.polygon, b.polygon, atol=1e-6)
            np.testing.assert_allclose(a.centerline, b.centerline, atol=1e-6)
        for a, b in zip(got.scene.traffic_lights, s.scene.traffic_lights, strict=True):
            np.testing.assert_allclose(a.stop_line, b.stop_line, atol=1e-6)
        np.testing.assert_allclose(got.input.velocity, s.input.velocity, atol=1e-9)
        np.testing.assert_allclose(got.input.acceleration, s.input.acceleration, atol=1e-9)
        assert [(a.length, a.width) for a in got.scene.agents] == [(b.length, b.width) for b in s.scene.agents]
        assert got.scene.speed_limit == s.scene.speed_limit


def test_missing_reference_progress_is_computed_by_the_reference_planner(samples):
    converter = GlobalRecordConverter()
    for s in samples[:10]:
        record = _record(s)
        del record["reference_progress"]
        assert converter.convert(record).scene.reference_progress == pytest.approx(s.scene.reference_progress, abs=1.0)


def test_commands_one_hot_and_from_the_future(samples):
    s = samples[0]
    converter = GlobalRecordConverter()
    assert converter.convert(_record(s, command=[0, 0, 1, 0])).input.nav_command == "Turn Right"
    assert converter.convert(_record(s, command=[1, 0, 0, 0])).input.nav_command == "Turn Left"
    for unknown in ([0, 0, 0, 1], [0, 0, 0, 0]):  # NAVSIM's fourth entry: no command in the log (was "Turn Left")
        got = converter.convert(_record(s, command=unknown)).input.nav_command
        assert got == command_from_future(np.asarray(s.expert)), unknown
    t = np.arange(1, 9) * 0.5
    straight = np.stack([5 * t, np.zeros(8), np.zeros(8)], axis=-1)
    left = np.stack([5 * t, 2.6 * (5 * t / 20) ** 2, np.zeros(8)], axis=-1)  # y(x = 20 m) = 2.6 m
    right = left * [1, -1, 1]
    assert command_from_future(straight) == "Go Straight"
    assert command_from_future(left) == "Turn Left" and command_from_future(right) == "Turn Right"
    assert command_from_future(left * [1, 0.7, 1]) == "Go Straight"  # about 1.8 m < 2 m at 20 m
    at_two = [[18, 0, 0], [18, 2, 0], [20, 2, 0], [25, 2, 0], [30, 2, 0], [35, 2, 0], [40, 2, 0], [45, 2, 0]]
    assert command_from_future(np.asarray(at_two, float)) == "Turn Left"  # 2 m exactly 20 m along: ">= 2 m"
    late = np.stack([10 * t, np.where(10 * t > 20, 3.0 * (10 * t - 20) / 20, 0.0), np.zeros(8)], axis=-1)
    assert command_from_future(late) == "Go Straight"  # straight for its first 20 m, 3 m left only at 40 m
    with pytest.raises(SchemaError) as err:  # a one-hot is [left, straight, right, ...]
        converter.convert(_record(s, command=[1, 0]))
    assert err.value.field == "command"
    record = _record(s)
    del record["command"]
    assert converter.convert(record).input.nav_command == command_from_future(np.asarray(s.expert))


def test_agent_categories_map_onto_the_schema_types():
    assert agent_type("vehicle.car") == agent_type("vehicle") == "vehicle"
    assert agent_type("human.pedestrian.adult") == agent_type("pedestrian") == "pedestrian"
    assert agent_type("vehicle.bicycle") == agent_type("bicycle") == "bicycle"
    assert agent_type("movable_object.barrier") == agent_type("traffic_cone") == agent_type("czone_sign") == "static"
    with pytest.raises(SchemaError):
        agent_type("animal")


def test_malformed_records_name_the_field(samples):
    converter = GlobalRecordConverter()
    record = _record(samples[0])
    record["future"] = record["future"][:7]
    with pytest.raises(SchemaError) as err:
        converter.convert(record)
    assert err.value.field == "expert"
    record = _record(samples[0], route=[[1.0, 2.0, 3.0]])
    with pytest.raises(SchemaError) as err:
        converter.convert(record)
    assert err.value.field == "route"
    record = _record(samples[0])
    del record["ego"]["vx"]
    with pytest.raises(SchemaError) as err:
        converter.convert(record)
    assert err.value.field == "ego"


def test_field_map_documents_every_schema_part():
    fields = " ".join(m.field for m in FIELD_MAP)
    for name in ("sample_id", "frames", "velocity", "history", "nav_command", "expert", "drivable_area", "lanes",
                 "route", "agents", "traffic_lights", "reference_progress"):
        assert name in fields
    assert all(m.nuscenes and m.navsim for m in FIELD_MAP)
