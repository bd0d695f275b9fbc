"""The sharded learner's per-iteration contracts on one gloo rank, in this process: old log-probs
captured once per iteration across its optimiser steps, and a non-finite input in a rank's first
group reported as "inputs"."""
from __future__ import annotations

import copy

import torch

from learner.learner import LearnerSettings
from tests.learner.test_learner import PAD, groups_of, make_learner


def test_sharded_old_logprobs_are_captured_once_per_iteration():
    """Learner docstring (sharded: 'on top of the Learner's'): with old=None a group's old log-probs are
    captured at its first forward pass; a 2-step update on one rank equals the one-process one."""
    from learner.sharded import ShardedLearner, host_group
    from services.local import free_port
    from tests.learner.test_learner import tiny_llama

    single = make_learner(updates_per_iteration=2)
    expected = single.update(groups_of(), None, single.ref_logprobs(groups_of()))
    with host_group(0, 1, free_port()):
        policy = tiny_llama(0)
        sharded = ShardedLearner(policy, copy.deepcopy(policy), PAD,
                                 LearnerSettings(lr=1e-3, warmup_ratio=0.0, total_steps=100, updates_per_iteration=2))
        got = sharded.update(groups_of(), None, sharded.ref_logprobs(groups_of()))
        exported = sharded.export_weights()
    assert got["ratio_max"] > 1.0
    assert abs(got["ratio_max"] - expected["ratio_max"]) < 1e-5 and abs(got["loss"] - expected["loss"]) < 1e-6
    ref = single.export_weights()
    assert all(torch.allclose(exported[k], ref[k], atol=1e-5) for k in ref)


def test_sharded_non_finite_input_in_a_ranks_first_group_is_said_as_inputs():
    """sharded.py docstring: the step is skipped with the reason "inputs" if any rank saw such inputs."""
    from learner.sharded import ShardedLearner, host_group
    from services.local import free_port
    from tests.learner.test_learner import tiny_llama

    with host_group(0, 1, free_port()):
        policy = tiny_llama(0)
        sharded = ShardedLearner(policy, copy.deepcopy(policy), PAD,
                                 LearnerSettings(lr=1e-3, warmup_ratio=0.0, total_steps=100))
        ref = sharded.ref_logprobs(groups_of())
        ref[0][0, 0] = float("nan")  # the first of the rank's two groups
        got = sharded.update(groups_of(), None, ref)
    assert got["steps_skipped"] == 1 and got["skipped_nonfinite_inputs"] == 1


