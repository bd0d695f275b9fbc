"""qsgrpo.loop.to_train_group: the learner's view of a group keeps the stale-version check whole (SPEC 6)."""
from __future__ import annotations

import pytest

from actor.groups import Group, GroupMember
from learner.learner import StaleGroupError
from qsgrpo.loop import to_train_group


def member(tokens, reward, version, source="root"):
    return GroupMember(token_ids=tuple(tokens), text="", reward=reward, logprobs=(-0.5,) * len(tokens),
                       source=source, version=version, generated_version=version)


def group(*members, images=()):
    return Group(sample_id="s-7", prompt_ids=(1, 2, 3), members=list(members), short=False, branch="no_cache",
                 buffer_event="none", images=images)


def test_the_train_group_carries_the_frames_members_tokens_rewards_and_common_version():
    cached = GroupMember(token_ids=(4, 5), text="", reward=2.1, logprobs=(-0.1, -0.2), source="cache",
                         version=3, generated_version=1)  # sampled by version 1, re-scored under pi_old = 3
    train = to_train_group(group(cached, member([6], 0.4, 3), member([7, 8, 9], 0.0, 3), images=("f0.png", "f1.png")))
    assert (train.prompt_ids, train.responses, train.rewards, train.version, train.images) == (
        [1, 2, 3], [[4, 5], [6], [7, 8, 9]], [2.1, 0.4, 0.0], 3, ("f0.png", "f1.png"))


def test_a_member_of_another_version_is_refused_even_behind_tau_star():
    with pytest.raises(StaleGroupError, match=r"s-7 mixes pi_old versions \[2, 3\]"):
        to_train_group(group(member([4], 2.1, 3, "mcts_best"), member([6], 0.4, 3), member([7], 0.0, 2)))


def test_an_empty_response_is_refused_naming_the_prompt_that_left_it_no_room():
    """The engine answers a prompt with no room left under engine.max_model_len with empty
    completions (actor.vllm_engine, "Room"); the learner cannot train on them, and says why."""
    from qsgrpo.config import ConfigRefused

    with pytest.raises(ConfigRefused, match=r"engine.max_model_len: the prompt of sample s-7 \(3 tokens\) leaves "
                                            r"no room for a response; raise it \(a resume may\)"):
        to_train_group(group(member([], 0.0, 3), member([], 0.0, 3)))
