"""The sharded learner's per-iteration contracts on one gloo rank: old log-probs captured once per
iteration across its optimiser steps, and a non-finite input in a rank's first group reported as
"inputs". The rank runs in a process of its own (`in_own_process`): the test process may already
hold a default process group (an in-process vLLM engine of an earlier test keeps one), and a second
`init_process_group` is refused."""
from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import torch

from learner.learner import LearnerSettings
from tests.learner.test_learner import PAD, groups_of, make_learner

ROOT = Path(__file__).resolve().parents[2]


def one_rank(scenario: str, out: str) -> None:
    """Rank 0 of a one-process group runs `scenario` and saves its metrics (and weights) to `out`."""
    from learner.sharded import ShardedLearner, host_group
    from services.local import free_port
    from tests.learner.test_learner import tiny_llama

    with host_group(0, 1, free_port()):
        policy = tiny_llama(0)
        updates = 2 if scenario == "two_updates" else 1
        sharded = ShardedLearner(policy, copy.deepcopy(policy), PAD, LearnerSettings(
            lr=1e-3, warmup_ratio=0.0, total_steps=100, updates_per_iteration=updates))
        ref = sharded.ref_logprobs(groups_of())
        if scenario == "nan_in_first_group":
            ref[0][0, 0] = float("nan")  # the first of the rank's two groups
        metrics = sharded.update(groups_of(), None, ref)
        torch.save({"metrics": metrics, "weights": sharded.export_weights()}, out)


def in_own_process(scenario: str, tmp_path: Path) -> dict:
    out = tmp_path / f"{scenario}.pt"
    code = f"from tests.learner.test_sharded_steps import one_rank; one_rank({scenario!r}, {str(out)!r})"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    return torch.load(out)


def test_sharded_old_logprobs_are_captured_once_per_iteration(tmp_path):
    """Learner docstring (sharded: 'on top of the Learner's'): with old=None a group's old log-probs are
    captured at its first forward pass; a 2-step update on one rank equals the one-process one."""
    single = make_learner(updates_per_iteration=2)
    expected = single.update(groups_of(), None, single.ref_logprobs(groups_of()))
    got = in_own_process("two_updates", tmp_path)
    metrics, exported = got["metrics"], got["weights"]
    assert metrics["ratio_max"] > 1.0
    assert abs(metrics["ratio_max"] - expected["ratio_max"]) < 1e-5 and abs(metrics["loss"] - expected["loss"]) < 1e-6
    ref = single.export_weights()
    assert all(torch.allclose(exported[k], ref[k], atol=1e-5) for k in ref)


def test_sharded_non_finite_input_in_a_ranks_first_group_is_said_as_inputs(tmp_path):
    """sharded.py docstring: the step is skipped with the reason "inputs" if any rank saw such inputs."""
    metrics = in_own_process("nan_in_first_group", tmp_path)["metrics"]
    assert metrics["steps_skipped"] == 1 and metrics["skipped_nonfinite_inputs"] == 1
