"""What each rank of tests/learner/test_sharded.py runs (a spawned process of a 2-rank gloo group).

Every scenario writes its results to `<out>/<scenario>-rank<r>.pt`; the test compares them with a
one-process Learner run in the test's own process.
"""
from __future__ import annotations

import copy
import os
from pathlib import Path

import torch

from learner.learner import LearnerSettings
from learner.sharded import ShardedLearner, host_group
from tests.learner.test_learner import PAD, groups_of, tiny_llama

SETTINGS = dict(lr=3e-3, max_grad_norm=0.5, weight_decay=0.01, warmup_ratio=0.0, total_steps=100)


def three_groups():
    """Three groups over two ranks: shares of two and one, so rank 1 runs a padding pass (no version
    check: each iteration reuses them)."""
    from learner.learner import TrainGroup

    return groups_of(None) + [TrainGroup([4, 4, 9], [[80, 81], [90, 91, 92]], [0.3, 1.9])]


def make(seed=0, tied=False, **settings):
    policy = tiny_llama(seed, tied)
    return ShardedLearner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**{**SETTINGS, **settings}))


def make_vlm(**settings):
    from tests.learner.tiny_vlm import processor, tiny_qwen2_vl

    policy = tiny_qwen2_vl()
    return ShardedLearner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**{**SETTINGS, **settings}),
                          processor=processor())


def vlm_groups(out: str):
    """Two groups with their own frames (written by the test beforehand, `write_vlm_frames`) and
    one without: shares of two and one, so rank 1's passes are one frame-less group and a padding
    pass with frames."""
    from learner.learner import TrainGroup
    from tests.learner.test_learner_vlm import PROMPT, RESPONSES

    frames = [tuple(sorted(str(f) for f in (Path(out) / f"frames{i}").iterdir())) for i in range(2)]
    return [TrainGroup(PROMPT, RESPONSES, [1.0, 0.0], images=frames[0]),
            TrainGroup(PROMPT, RESPONSES[::-1], [0.3, 0.9], images=frames[1]),
            TrainGroup([7, 8, 9], [[10, 11], [13]], [0.0, 1.0])]  # no frames: rank 1 runs no vision tower for it


def frameless_groups():
    """Two VLM groups without frames."""
    from learner.learner import TrainGroup

    return [TrainGroup([7, 8, 9], [[10, 11], [13]], [0.0, 1.0]), TrainGroup([7, 9], [[12, 14, 15], [11]], [0.7, 0.1])]


def write_checkpoint(model, out: str, name: str) -> None:
    """`model` saved whole to `<out>/<name>`, and its config alone to `<out>/<name>-config-only`
    (the dir rank 1 loads from: it must read no weights)."""
    import shutil

    model.save_pretrained(os.path.join(out, name))
    os.makedirs(os.path.join(out, f"{name}-config-only"))
    shutil.copy(os.path.join(out, name, "config.json"), os.path.join(out, f"{name}-config-only"))


def from_checkpoint(out: str, name: str, rank: int, **kwargs) -> ShardedLearner:
    """`ShardedLearner.from_pretrained` where only rank 0's dir holds the weights."""
    model_dir = os.path.join(out, name if rank == 0 else f"{name}-config-only")
    return ShardedLearner.from_pretrained(model_dir, PAD, LearnerSettings(**SETTINGS), **kwargs)


def write_vlm_frames(out: str) -> None:
    from tests.learner.tiny_vlm import write_frames

    for i in range(2):
        (Path(out) / f"frames{i}").mkdir()
        write_frames(Path(out) / f"frames{i}", 2, seed=i)


def response_logprobs(model) -> torch.Tensor:
    """The first group's teacher-forced log-probs under a plain (unsharded) module."""
    from learner.model import collate_group, group_logprobs

    group = groups_of(None)[0]
    with torch.no_grad():
        return group_logprobs(model, collate_group(group.prompt_ids, group.responses, PAD))[0]


def iterate(learner, groups):
    return learner.update(groups, None, learner.ref_logprobs(groups))


def run(rank: int, world: int, port: int, out: str) -> None:
    torch.set_num_threads(1)
    # a collective one rank skips fails in a minute instead of hanging the suite
    with host_group(rank, world, port, timeout_s=60):
        save = lambda name, value: torch.save(value, os.path.join(out, f"{name}-rank{rank}.pt"))
        # two iterations on three groups (uneven shares), then the whole state and weights
        learner = make()
        metrics = [iterate(learner, three_groups()) for _ in range(2)]
        policy = learner.cpu_policy()
        save("train", {"metrics": metrics, "state": learner.state(), "weights": learner.export_weights(),
                       "policy": policy, "policy_logprobs": None if policy is None else response_logprobs(policy),
                       "ref_shapes": [tuple(t.shape) for t in learner.ref_logprobs(three_groups())]})
        # one group over two ranks: rank 1 has no share at all
        single = make()
        save("one_group", {"metrics": iterate(single, groups_of()[:1]), "weights": single.export_weights()})
        # a NaN in rank 1's reference log-probs: both ranks skip, nothing moves
        guarded = make()
        groups = groups_of()
        ref = guarded.ref_logprobs(groups)
        if rank == 1:
            ref[0][0, 0] = float("nan")
        before = guarded.export_weights()
        skipped = guarded.update(groups, None, ref)
        save("nan", {"metrics": skipped, "before": before, "after": guarded.export_weights(), "step": guarded.step})
        # a NaN in the first of rank 0's two groups (three groups: shares of two and one) says "inputs"
        first = make()
        groups = three_groups()
        ref = first.ref_logprobs(groups)
        if rank == 0:
            ref[0][0, 0] = float("nan")
        save("nan_first_group", {"metrics": first.update(groups, None, ref)})
        # two optimiser steps per iteration: old log-probs captured at the first step's forward pass only
        twice = make(updates_per_iteration=2)
        save("two_updates", {"metrics": iterate(twice, three_groups()), "weights": twice.export_weights()})
        # bfloat16 passes over float32 shards (FSDP's mixed precision)
        mixed = make(compute_dtype="bfloat16")
        from tests.learner.test_learner import linear_output_dtypes

        seen, handles = linear_output_dtypes(mixed.policy)
        metrics = iterate(mixed, three_groups())
        for handle in handles:
            handle.remove()
        moments = [v for state in mixed.optimizer.state.values() for k, v in state.items() if k != "step"]
        save("bf16", {"metrics": metrics, "seen": set(seen), "weights": mixed.export_weights(),
                      "param_dtypes": {p.dtype for p in mixed.policy.parameters()},
                      "moment_dtypes": {m.dtype for m in moments}})
        # the state before any step, then one step (an empty AdamW state must stay empty)
        fresh = make()
        first_state = fresh.state()
        fresh_metrics = iterate(fresh, three_groups())
        empty = make()
        empty.load_state(torch.load(os.path.join(out, "empty_state.pt"), weights_only=True))
        save("fresh", {"state": first_state, "metrics": fresh_metrics, "weights": fresh.export_weights(),
                       "loaded_metrics": iterate(empty, three_groups()), "loaded_weights": empty.export_weights()})
        # the checkpoint's generation config is the SFT policy's
        tuned = tiny_llama(0)
        tuned.generation_config.eos_token_id, tuned.generation_config.temperature = [2, 7], 0.7
        tuned.generation_config.do_sample = True
        sharded = ShardedLearner(tuned, copy.deepcopy(tuned), PAD, LearnerSettings(**SETTINGS))
        policy = sharded.cpu_policy()
        save("generation", None if policy is None else policy.generation_config.to_dict())
        # from a checkpoint dir (tied embeddings, its own generation config): rank 1 reads only the config
        if rank == 0:  # meta models need their source on rank 0 (checked before any collective)
            with torch.device("meta"):
                meta = tiny_llama(0)
            try:
                ShardedLearner(meta, copy.deepcopy(meta), PAD, device="cpu")
            except ValueError as exc:
                save("no_source", str(exc))
        loaded = from_checkpoint(out, "sft", rank)
        metrics = iterate(loaded, three_groups())
        policy = loaded.cpu_policy()
        save("pretrained", {"metrics": metrics, "weights": loaded.export_weights(),
                            "tied": loaded.policy.lm_head.weight is loaded.policy.model.embed_tokens.weight,
                            "generation": None if policy is None else policy.generation_config.to_dict()})
        # a checkpoint stored in bfloat16: rank 0 reads it so (the source's parameters, seen by a spy
        # on the loader), the float32 shards receive it upcast, and the step is the float32 load's
        import learner.model

        read, load = set(), learner.model.load_policy

        def spy(path, dtype=torch.float32):
            model = load(path, dtype)
            read.update(p.dtype for p in model.parameters())
            return model

        learner.model.load_policy = spy
        try:
            stored = from_checkpoint(out, "sft_bf16", rank)
        finally:
            learner.model.load_policy = load
        metrics, policy = iterate(stored, three_groups()), stored.cpu_policy()
        save("stored_bf16", {"read": read, "metrics": metrics, "weights": stored.export_weights(),
                             "param_dtypes": {p.dtype for p in stored.policy.parameters()},
                             "buffers": None if policy is None else dict(policy.named_buffers())})
        # a VLM (tiny Qwen2-VL), from a checkpoint dir as above: groups with and without frames
        from tests.learner.tiny_vlm import processor

        vlm = from_checkpoint(out, "vlm_sft", rank, processor=processor())
        save("vlm", {"metrics": iterate(vlm, vlm_groups(out)), "weights": vlm.export_weights()})
        # a VLM mini-batch without frames: the vision tower gets no gradient, no AdamW state, no decay;
        # then a one-process VLM state taken after such a batch (no AdamW state for the tower) resumes
        plain = make_vlm(weight_decay=0.1)
        metrics = iterate(plain, frameless_groups())
        states = sum(1 for _ in plain.optimizer.state)
        saved = plain.state()["optimizer"]
        resumed_vlm = make_vlm(weight_decay=0.1)
        resumed_vlm.load_state(torch.load(os.path.join(out, "vlm_frameless_state.pt"), weights_only=True))
        save("vlm_frameless", {"metrics": metrics, "weights": plain.export_weights(), "states": states,
                               "saved_states": sorted(saved.get("state", {})),
                               "resumed_states": sum(1 for _ in resumed_vlm.optimizer.state),
                               "resumed_metrics": iterate(resumed_vlm, vlm_groups(out)),
                               "resumed_weights": resumed_vlm.export_weights()})
        # a one-process state (tied embeddings) loaded into the group, then one more iteration; as on
        # a resume, policy and reference start from the SFT weights (seed 2) and the state moves the policy
        state = torch.load(os.path.join(out, "one_process_state.pt"), weights_only=True)
        resumed = make(seed=2, tied=True)
        resumed.load_state(state)
        save("resumed", {"metrics": iterate(resumed, three_groups()), "weights": resumed.export_weights(),
                         "version": resumed.version, "step": resumed.step})
