"""The reward r(tau, xi) of SPEC 1 with hand-computed values."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driving.metrics import pdm_score
from driving.response import format_response
from driving.rewards import HQ_THRESHOLD, MAX_REWARD, REWARDS, get_reward, reward_breakdown, total_reward
from handmade import T, parked, road_scene, sample_for, straight_poses

STEPS = ["Plan: straight road, keep lane.", "Motion: hold 8 m/s."]


def text_for(poses) -> str:
    return format_response(STEPS, "Keep lane at 8 m/s.", poses)


@pytest.fixture
def sample():
    return sample_for(road_scene(v0=8.0, reference_progress=32.0), straight_poses(8.0))


def test_constants():
    assert HQ_THRESHOLD == {"nuscenes": 1.8, "navsim": 2.05}
    assert MAX_REWARD == pytest.approx(2.2)


def test_one_metre_offset_nuscenes(sample):
    pred = np.asarray(sample.expert) + [0.0, 1.0, 0.0]
    parts = reward_breakdown(text_for(pred), sample, "nuscenes")
    assert parts["l2"] == pytest.approx(1.0) and parts["fde"] == pytest.approx(1.0)
    assert parts["traj"] == pytest.approx(2 * math.exp(-1))
    assert total_reward(text_for(pred), sample, "nuscenes") == pytest.approx(0.2 + 2 * math.exp(-1))


def test_exact_expert_gets_the_maximum(sample):
    assert total_reward(text_for(sample.expert), sample, "nuscenes") == pytest.approx(2.2)
    # Same road, nothing around, expert progress equals the reference: PDMS = 1.
    assert total_reward(text_for(sample.expert), sample, "navsim") == pytest.approx(2.2, abs=1e-3)


def test_nuscenes_uses_only_the_first_six_points(sample):
    pred = np.asarray(sample.expert, dtype=float).copy()
    pred[6:, 1] += 5.0  # 3.5 and 4 s are outside H = 6
    assert total_reward(text_for(pred), sample, "nuscenes") == pytest.approx(2.2)
    navsim = reward_breakdown(text_for(pred), sample, "navsim")
    assert navsim["l2"] == pytest.approx(10.0 / 8) and navsim["fde"] == pytest.approx(5.0)


def test_fde_is_the_last_points_error_and_headings_do_not_count(sample):
    # SPEC 1: FDE_H = ||p_hat_H - p_H||, displacements from positions only.
    pred = np.asarray(sample.expert, dtype=float).copy()
    pred[2, 1] += 2.0  # 2 m off at point 3 only: in L2_6, not in FDE_6
    parts = reward_breakdown(text_for(pred), sample, "nuscenes")
    assert parts["l2"] == pytest.approx(2.0 / 6) and parts["fde"] == pytest.approx(0.0)
    turned = np.asarray(sample.expert, dtype=float).copy()
    turned[:, 2] += 1.0  # every heading 1 rad off, positions exact
    parts = reward_breakdown(text_for(turned), sample, "nuscenes")
    assert parts["l2"] == 0.0 and parts["fde"] == 0.0 and parts["total"] == pytest.approx(2.2)


def test_navsim_adds_the_pdm_score(sample):
    scene = road_scene([parked("cone", 40.0, 0.0, kind="static", length=0.5, width=0.5)], v0=8.0,
                       reference_progress=32.0)
    s = sample_for(scene, straight_poses(8.0))
    pred = straight_poses(9.0)  # 1 m/s faster: errors 0.5 k m at t = 0.5 k s
    expected_l2 = float(np.mean(0.5 * np.arange(1, 9) * 1.0))
    pdm = pdm_score(np.round(pred, 2), scene)
    parts = reward_breakdown(text_for(pred), s, "navsim")
    assert parts["l2"] == pytest.approx(expected_l2, abs=0.01)
    assert parts["pdms"] == pdm.score and parts["nc"] == pdm.nc
    assert parts["total"] == pytest.approx(0.2 + math.exp(-parts["l2"]) + pdm.score)
    assert pdm.nc == 0.5  # it reaches the cone at 40 m


@pytest.mark.parametrize("benchmark", ["nuscenes", "navsim"])
def test_invalid_format_gives_zero(sample, benchmark):
    for bad in ("", text_for(sample.expert) + " trailing", text_for(sample.expert).replace("<meta_action>", "<meta>")):
        assert total_reward(bad, sample, benchmark) == 0.0
        parts = reward_breakdown(bad, sample, benchmark)
        assert parts["fmt"] == 0.0 and parts["traj"] == 0.0 and parts["error"]


def test_registry_by_name(sample):
    assert set(REWARDS) == {"nuscenes", "navsim"}
    text = text_for(np.asarray(sample.expert) + [0.0, 1.0, 0.0])
    for name in REWARDS:
        assert get_reward(name)(text, sample) == total_reward(text, sample, name)
    with pytest.raises(ValueError, match="unknown reward 'os.system'.*navsim.*nuscenes"):
        get_reward("os.system")
    with pytest.raises(ValueError, match="unknown reward"):
        total_reward(text, sample, "carla")


def test_breakdown_parts_add_up(sample):
    pred = np.stack([8.0 * T, 0.2 * T, np.zeros(8)], axis=1)
    for benchmark in ("nuscenes", "navsim"):
        p = reward_breakdown(text_for(pred), sample, benchmark)
        assert p["fmt"] == 1.0 and p["error"] is None
        assert p["total"] == pytest.approx(0.2 * p["fmt"] + 1.0 * p["traj"])
        assert 0.2 <= p["total"] <= 2.2


def test_scoring_imports_no_heavy_frameworks():
    code = ("import sys, driving.rewards, driving.metrics, driving.response, driving.geometry; "
            "heavy = [m for m in ('torch', 'ray', 'vllm', 'redis', 'fastapi') if m in sys.modules]; "
            "assert not heavy, heavy")
    root = Path(__file__).resolve().parents[2]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-1e300, 1e300, allow_nan=False)] * 3), min_size=8, max_size=8))
def test_any_valid_text_scores_in_range(poses):
    sample = sample_for(road_scene(v0=8.0, reference_progress=32.0), straight_poses(8.0))
    text = text_for(poses)
    for benchmark in ("nuscenes", "navsim"):
        r = total_reward(text, sample, benchmark)
        assert 0.2 <= r <= 2.2 + 1e-12
