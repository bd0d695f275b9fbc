"""JobConfig.hq_threshold: delta_hq is a threshold on the reward the job trains on (SPEC 1)."""
from __future__ import annotations

import pytest
from pydantic import ValidationError

from driving import rewards
from qsgrpo.config import JobConfig


@pytest.mark.parametrize("fields, expected", [
    ({}, 2.05),                                                # navsim by default
    ({"benchmark": "nuscenes"}, 1.8),
    ({"benchmark": "navsim", "reward": "nuscenes"}, 1.8),      # the reward's scale, not the benchmark's
    ({"benchmark": "nuscenes", "reward": "navsim"}, 2.05),
    ({"reward": "nuscenes", "buffer": {"hq_threshold": 1.6}}, 1.6),
])
def test_delta_hq_follows_the_reward_unless_set(fields, expected):
    assert JobConfig.model_validate(fields).hq_threshold == expected


def test_a_reward_without_a_spec_threshold_needs_one_set(monkeypatch):
    monkeypatch.setitem(rewards.REWARDS, "lane_keeping", rewards.nuscenes_reward)
    with pytest.raises(ValidationError, match="buffer.hq_threshold"):
        JobConfig.model_validate({"reward": "lane_keeping"})
    assert JobConfig.model_validate({"reward": "lane_keeping", "buffer": {"hq_threshold": 1.5}}).hq_threshold == 1.5
