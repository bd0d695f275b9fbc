"""The Learner on a tiny random Llama: update direction, frozen reference, NaN guard, exact resume."""
import copy
import io
import math
import random

import numpy as np
import pytest
import torch
from transformers import LlamaConfig, LlamaForCausalLM

from learner.algos import batch_loss, group_advantages
from learner.learner import Learner, LearnerSettings, LRSchedule, StaleGroupError, TrainGroup
from learner.model import collate, collate_group, continuation_logprobs, group_logprobs

PAD = 0


def tiny_llama(seed: int, tied: bool = False, **config) -> LlamaForCausalLM:
    """`config`: further LlamaConfig fields (attention_dropout, say)."""
    torch.manual_seed(seed)
    config = LlamaConfig(vocab_size=100, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=64,
                         tie_word_embeddings=tied, pad_token_id=PAD, bos_token_id=1, eos_token_id=2, **config)
    return LlamaForCausalLM(config).to(torch.float32)


def groups_of(version=0):
    return [
        TrainGroup([5, 6, 7, 8], [[10, 11, 12], [20, 21, 22, 23, 24], [30, 31], [40, 41, 42, 43]],
                   [1.0, 0.0, 0.5, 0.0], version),
        TrainGroup([9, 3], [[50, 51, 52, 53], [60], [70, 71, 72]], [0.2, 2.0, 1.1], version),
    ]


def make_learner(seed=0, **settings) -> Learner:
    policy = tiny_llama(seed)
    base = dict(lr=1e-3, warmup_ratio=0.0, total_steps=100)
    return Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**{**base, **settings}))


def response_logprob(model, group, i):
    batch = collate([group.prompt_ids], [group.responses[i]], PAD)
    with torch.no_grad():
        values, mask = continuation_logprobs(model, batch)
    return float(values[mask].mean())


def weights(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def run_iteration(learner, groups):
    return learner.update(groups, learner.old_logprobs(groups), learner.ref_logprobs(groups))


def test_positive_advantage_response_rises():
    learner = make_learner(lr=2e-3)
    groups = groups_of()
    before = [response_logprob(learner.policy, groups[0], i) for i in range(4)]
    metrics = run_iteration(learner, groups)
    after = [response_logprob(learner.policy, groups[0], i) for i in range(4)]
    assert after[0] > before[0]  # reward 1.0, the only clearly positive advantage
    assert after[1] < before[1] and after[3] < before[3]  # reward 0: negative advantage
    assert metrics["steps_taken"] == 1 and metrics["first_step_ratio_dev"] < 1e-6
    assert metrics["tokens"] == 14 + 8


def test_a_group_of_equal_rewards_leaves_the_weights_where_they_are():
    """SPEC 6: equal rewards give A_i = 0, so with the policy at the reference (KL gradient 0) the
    step is 0. In float32 the mean of eight rewards of 1.3 is one ulp off, and before this guard
    that ulp over eps was a same-sign advantage of about -1e-3 that AdamW scaled to a full lr step."""
    learner = make_learner(lr=1e-3, weight_decay=0.0)
    rewards = [1.3] * 8
    assert float(torch.tensor(rewards).mean()) != float(torch.tensor(rewards)[0])  # the rounding this is about
    group = TrainGroup([5, 6, 7], [[10 + i, 20 + i, 30 + i] for i in range(8)], rewards, 0)
    before = weights(learner.policy)
    metrics = run_iteration(learner, [group])
    assert metrics["steps_taken"] == 1 and metrics["grad_norm"] == 0.0
    assert same(before, weights(learner.policy))


def test_update_matches_a_hand_written_step():
    """Gradient accumulation over groups equals one backward of the mini-batch mean loss."""
    learner = make_learner(lr=3e-3, max_grad_norm=0.5, weight_decay=0.01)
    twin = copy.deepcopy(learner.policy)
    groups = groups_of()
    old, ref = learner.old_logprobs(groups), learner.ref_logprobs(groups)
    metrics = learner.update(groups, old, ref)

    opt = torch.optim.AdamW(twin.parameters(), lr=3e-3, weight_decay=0.01)
    parts = []
    for g, o, r in zip(groups, old, ref):
        logp, mask = group_logprobs(twin, collate_group(g.prompt_ids, g.responses, PAD))
        parts.append((logp, o, r, group_advantages(torch.tensor(g.rewards)), mask))
    loss, stats = batch_loss(parts, clip_eps=0.2, beta=0.001)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(twin.parameters(), 0.5)
    opt.step()
    assert abs(metrics["loss"] - float(loss.detach())) < 1e-6
    assert abs(metrics["grad_norm"] - float(norm)) < 1e-5
    assert metrics["kl_mean"] == pytest.approx(float(stats["kl_mean"]), abs=1e-9)
    for (name, p), q in zip(learner.policy.named_parameters(), twin.parameters()):
        assert torch.allclose(p, q, atol=1e-7), name


@pytest.mark.parametrize("updates", [1, 3])
def test_old_none_takes_the_old_logprobs_from_the_first_forward_pass(updates):
    """SPEC 6's old log-probs without a separate pass: the same update, bit for bit."""
    explicit, reused = make_learner(updates_per_iteration=updates), make_learner(updates_per_iteration=updates)
    groups = groups_of()
    a = explicit.update(groups, explicit.old_logprobs(groups), explicit.ref_logprobs(groups))
    b = reused.update(groups, None, reused.ref_logprobs(groups))
    assert b["first_step_ratio_dev"] == 0.0  # rho = 1 exactly on the first step
    assert b["steps_taken"] == updates and a["loss"] == b["loss"] and a["kl_mean"] == b["kl_mean"]
    assert same(weights(explicit.policy), weights(reused.policy))


def test_old_none_after_a_step_skipped_part_way_captures_the_rest_under_pi_old():
    """Step 1 dies on group 2's forward (NaN): nothing moved, so step 2 captures group 2 then."""
    def poison_group_2_in_step_1():
        seen = {"group_2": False, "step_2": False}

        def hook(module, args, out):  # group 1 has 4 responses, group 2 has 3 (groups_of)
            if out.shape[0] == 4 and seen["group_2"]:
                seen["step_2"] = True
            if out.shape[0] == 3 and not seen["step_2"]:
                seen["group_2"] = True
                return out * float("nan")
            return out
        return hook

    explicit, reused = make_learner(updates_per_iteration=2), make_learner(updates_per_iteration=2)
    groups = groups_of()
    old = explicit.old_logprobs(groups)
    results = []
    for learner, given in ((explicit, old), (reused, None)):
        ref = learner.ref_logprobs(groups)
        handle = learner.policy.model.norm.register_forward_hook(poison_group_2_in_step_1())  # (B, L, H)
        results.append(learner.update(groups, given, ref))
        handle.remove()
    for metrics in results:
        assert metrics["steps_skipped"] == 1 and metrics["skipped_nonfinite_loss"] == 1
        assert metrics["steps_taken"] == 1
    assert results[0]["loss"] == results[1]["loss"]
    assert same(weights(explicit.policy), weights(reused.policy))


def test_reference_never_changes():
    learner = make_learner(lr=5e-3, updates_per_iteration=2)
    ref_before, pol_before = weights(learner.reference), weights(learner.policy)
    for _ in range(2):
        run_iteration(learner, groups_of(learner.version))
    assert same(weights(learner.reference), ref_before)
    assert not same(weights(learner.policy), pol_before)
    assert not learner.reference.training
    assert all(not p.requires_grad for p in learner.reference.parameters())


def test_every_pass_runs_each_groups_prompt_once():
    """Reference, old and update passes feed the model P + G*T positions per group (learner.model.
    group_logprobs), not G*(P + T); at the reference, reference and old log-probs are the same bits."""
    learner = make_learner()
    groups = groups_of()
    expected = sum(len(g.prompt_ids) + len(g.responses) * max(map(len, g.responses)) for g in groups)
    seen = {"reference": [], "policy": []}
    hooks = [getattr(learner, name).get_input_embeddings().register_forward_hook(
        lambda _m, args, _o, name=name: seen[name].append(args[0].numel())) for name in seen]
    try:
        ref = learner.ref_logprobs(groups)
        old = learner.old_logprobs(groups)
        assert sum(seen["reference"]) == sum(seen["policy"]) == expected
        seen["policy"].clear()
        learner.update(groups, None, ref)
        assert sum(seen["policy"]) == expected
    finally:
        for hook in hooks:
            hook.remove()
    assert all(torch.equal(r, o) for r, o in zip(ref, old))


def test_a_policy_with_length_scaled_rope_runs_the_padded_rows():
    torch.manual_seed(0)
    config = LlamaConfig(vocab_size=100, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=8, pad_token_id=PAD,
                         rope_parameters={"rope_type": "dynamic", "factor": 2.0, "rope_theta": 10000.0})
    policy = LlamaForCausalLM(config)
    learner = Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(lr=1e-3, warmup_ratio=0.0, total_steps=10))
    groups = groups_of()
    (ref, *_), (old, *_) = learner.ref_logprobs(groups), learner.old_logprobs(groups)
    g = groups[0]
    with torch.no_grad():
        padded, _ = continuation_logprobs(learner.reference, collate([g.prompt_ids] * len(g.responses), g.responses, PAD))
    assert torch.equal(ref, padded) and torch.equal(old, padded)
    assert learner.update(groups, None, learner.ref_logprobs(groups))["steps_taken"] == 1


def test_nan_guard_skips_poisoned_loss():
    learner = make_learner()
    groups = groups_of()
    old, ref = learner.old_logprobs(groups), learner.ref_logprobs(groups)  # finite inputs
    hook = learner.policy.lm_head.register_forward_hook(lambda module, args, out: out * float("nan"))
    before = weights(learner.policy)
    metrics = learner.update(groups, old, ref)
    hook.remove()
    assert metrics["steps_skipped"] == 1 and metrics["skipped_nonfinite_loss"] == 1
    assert metrics["steps_taken"] == 0 and "loss" not in metrics
    assert same(weights(learner.policy), before)
    assert learner.step == 0 and learner.steps_skipped == 1 and learner.optimizer.state == {}


def test_nan_guard_skips_non_finite_inputs():
    learner = make_learner()
    groups = groups_of()
    groups[0].rewards[0] = math.inf  # advantages become NaN: refused before the forward pass
    before = weights(learner.policy)
    metrics = run_iteration(learner, groups)
    assert metrics["steps_skipped"] == 1 and metrics["skipped_nonfinite_inputs"] == 1
    assert metrics["steps_taken"] == 0 and "loss" not in metrics
    assert same(weights(learner.policy), before)
    assert learner.step == 0 and learner.steps_skipped == 1 and learner.optimizer.state == {}
    assert all(p.grad is None for p in learner.policy.parameters())
    metrics = run_iteration(learner, groups_of(learner.version))  # a clean step still works afterwards
    assert metrics["steps_taken"] == 1 and not same(weights(learner.policy), before)


@pytest.mark.parametrize("which", ["old", "ref"])
@pytest.mark.parametrize("bad", [math.inf, math.nan, -math.inf])
def test_nan_guard_skips_a_non_finite_old_or_reference_log_prob(which, bad):
    """A non-finite old or reference log-prob on a response token can leave the loss finite (+inf old
    gives ratio 0) or fail later under another name; the step is refused as its inputs, untaken."""
    learner = make_learner()
    groups = groups_of()
    given = {"old": learner.old_logprobs(groups), "ref": learner.ref_logprobs(groups)}
    given[which][0][0, 0] = bad  # the first response's first token, always a response token
    before = weights(learner.policy)
    metrics = learner.update(groups, given["old"], given["ref"])
    assert metrics["steps_skipped"] == 1 and metrics["skipped_nonfinite_inputs"] == 1
    assert metrics["steps_taken"] == 0 and same(weights(learner.policy), before)


def test_nan_guard_skips_infinite_gradient():
    learner = make_learner()
    first = next(learner.policy.parameters())
    handle = first.register_hook(lambda grad: grad * math.inf)
    before = weights(learner.policy)
    metrics = run_iteration(learner, groups_of())
    handle.remove()
    assert metrics["skipped_nonfinite_grad"] == 1 and metrics["steps_taken"] == 0
    assert same(weights(learner.policy), before)
    assert learner.scheduler.last_epoch == 0 and learner.version == 1


def test_state_round_trip_gives_identical_updates():
    a = make_learner(seed=0, lr=2e-3, warmup_ratio=0.5, total_steps=6, schedule="cosine",
                     updates_per_iteration=2)
    run_iteration(a, groups_of(0))
    buf = io.BytesIO()
    torch.save(a.state(), buf)
    buf.seek(0)
    saved = torch.load(buf, weights_only=True)

    b = make_learner(seed=1, lr=2e-3, warmup_ratio=0.5, total_steps=6, schedule="cosine",
                     updates_per_iteration=2)
    b.reference.load_state_dict(a.reference.state_dict())  # the reference is rebuilt from its source
    b.load_state(saved)
    assert (b.step, b.version) == (a.step, a.version) == (2, 1)
    assert same(weights(b.policy), weights(a.policy))
    draws = torch.rand(3), np.random.random(3), random.random()
    np.random.seed(7), random.seed(7)  # what a resumed process's seeding leaves (qsgrpo.run.seed_everything)
    b.load_state(saved)
    # the torch, numpy and python streams restored (vLLM's GPU runner seeds unseeded requests from numpy's)
    assert torch.equal(torch.rand(3), draws[0])
    assert np.array_equal(np.random.random(3), draws[1]) and random.random() == draws[2]

    ma, mb = run_iteration(a, groups_of(1)), run_iteration(b, groups_of(1))
    assert same(weights(a.policy), weights(b.policy))
    assert ma == mb
    # warm-up ceil(0.5 * 6) = 3 steps; this iteration ran steps k = 2, 3 at the peak lr
    assert ma["lr"] == pytest.approx(2e-3)
    next_lr = 2e-3 * 0.5 * (1 + math.cos(math.pi * 1 / 3))  # k = 4: a third into the decay
    assert a.optimizer.param_groups[0]["lr"] == pytest.approx(next_lr)
    assert b.optimizer.param_groups[0]["lr"] == pytest.approx(next_lr)


def test_a_run_extended_on_resume_continues_on_the_longer_schedule():
    """`qsgrpo train --set iterations=N --resume` with a larger N: the checkpoint's step count goes on
    under the new total. Before, the restored scheduler kept the old total, so with a cosine
    schedule every step past it ran at lr 0 (the extension trained nothing)."""
    short = make_learner(lr=2e-3, warmup_ratio=0.0, total_steps=2, schedule="cosine")
    run_iteration(short, groups_of(0))
    run_iteration(short, groups_of(1))
    assert short.optimizer.param_groups[0]["lr"] == pytest.approx(0.0)  # at the end of its 2 steps
    longer = make_learner(lr=2e-3, warmup_ratio=0.0, total_steps=4, schedule="cosine")
    longer.load_state(short.state())
    expected = 2e-3 * 0.5 * (1 + math.cos(math.pi * 2 / 4))  # k = 2 of 4
    assert longer.optimizer.param_groups[0]["lr"] == pytest.approx(expected)
    before = weights(longer.policy)
    assert run_iteration(longer, groups_of(2))["lr"] == pytest.approx(expected)
    assert not same(before, weights(longer.policy))
    assert longer.optimizer.param_groups[0]["lr"] == pytest.approx(2e-3 * 0.5 * (1 + math.cos(math.pi * 3 / 4)))


def test_a_run_extended_on_resume_does_not_warm_up_again():
    """The warm-up is `warmup_ratio` of the first run's total; raising the total on resume recomputed
    it, so a run past its warm-up went back into it (here 1 of 4 warm-up steps, lr x0.25)."""
    short = make_learner(lr=2e-3, warmup_ratio=0.25, total_steps=4, schedule="constant")
    for k in range(2):
        run_iteration(short, groups_of(k))
    assert short.optimizer.param_groups[0]["lr"] == pytest.approx(2e-3)  # past its 1 warm-up step
    longer = make_learner(lr=2e-3, warmup_ratio=0.25, total_steps=16, schedule="constant")
    longer.load_state(short.state())
    assert longer.scheduler.lr_lambdas[0].warmup == 1 and longer.scheduler.lr_lambdas[0].total == 16
    assert longer.optimizer.param_groups[0]["lr"] == pytest.approx(2e-3)
    assert run_iteration(longer, groups_of(2))["lr"] == pytest.approx(2e-3)


def test_version_bumps_and_stale_groups_are_refused():
    learner = make_learner(updates_per_iteration=3)
    metrics = run_iteration(learner, groups_of(0))
    assert learner.version == 1 and metrics["version"] == 1 and learner.step == 3
    assert metrics["steps_taken"] == 3 and metrics["ratio_max"] > 1.0  # later steps moved off pi_old
    with pytest.raises(StaleGroupError):
        run_iteration(learner, groups_of(0))
    run_iteration(learner, [TrainGroup([4], [[7, 8]], [1.0])])  # version None: not checked
    assert learner.version == 2


def test_export_weights_is_a_snapshot():
    learner = make_learner(lr=5e-3)
    exported = learner.export_weights()
    assert exported.keys() == learner.policy.state_dict().keys()
    frozen = {k: v.clone() for k, v in exported.items()}
    run_iteration(learner, groups_of())
    assert same(exported, frozen)
    assert not same(learner.export_weights(), frozen)


def test_lr_schedule_by_hand():
    warm = LRSchedule(warmup_ratio=0.25, total_steps=8, schedule="constant")
    assert [warm(k) for k in range(4)] == [0.5, 1.0, 1.0, 1.0]
    cos = LRSchedule(warmup_ratio=0.25, total_steps=8, schedule="cosine")
    assert cos(2) == 1.0 and cos(5) == pytest.approx(0.5) and cos(8) == pytest.approx(0.0)
    assert LRSchedule(0.0, 5, "constant")(0) == 1.0
    learner = make_learner(lr=1e-2, warmup_ratio=0.25, total_steps=8)
    lrs = [run_iteration(learner, groups_of(learner.version))["lr"] for _ in range(3)]
    assert lrs == pytest.approx([5e-3, 1e-2, 1e-2])


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError):
        TrainGroup([1], [[2], [3]], [1.0])
    with pytest.raises(ValueError):
        TrainGroup([1], [[]], [1.0])
    with pytest.raises(ValueError):
        LearnerSettings(schedule="linear")
    learner = make_learner()
    groups = groups_of()
    old = learner.old_logprobs(groups)
    with pytest.raises(ValueError):
        learner.update(groups, old[:1], learner.ref_logprobs(groups))
    with pytest.raises(ValueError):
        learner.update(groups, [o[:, :-1] for o in old], learner.ref_logprobs(groups))


def linear_output_dtypes(model) -> tuple[list, list]:
    """The dtype of every Linear's output, recorded while the hooks (returned too) are on."""
    seen, handles = [], []
    for module in model.modules():
        if isinstance(module, torch.nn.Linear):
            handles.append(module.register_forward_hook(lambda m, args, out: seen.append(out.dtype)))
    return seen, handles


def test_bfloat16_compute_keeps_float32_weights_and_optimiser_state():
    """optim.compute_dtype bfloat16: the passes' matmuls run in bfloat16 (autocast), the weights,
    their gradients and AdamW's moments stay float32, the log-probs come out float32 and near the
    float32 learner's, and the first step's ratio is exactly 1 (old log-probs from the same pass)."""
    exact, mixed = make_learner(lr=2e-3), make_learner(lr=2e-3, compute_dtype="bfloat16")
    groups = groups_of()
    seen, handles = linear_output_dtypes(mixed.reference)
    ref = mixed.ref_logprobs(groups)
    assert seen and set(seen) == {torch.bfloat16}
    for h in handles:
        h.remove()
    assert all(r.dtype == torch.float32 for r in ref)
    gap = max(float((a - b).abs().max()) for a, b in zip(ref, exact.ref_logprobs(groups)))
    assert 0 < gap < 0.1  # bfloat16 rounding, not another model
    before = response_logprob(mixed.policy, groups[0], 0)
    metrics = mixed.update(groups, None, ref)
    assert metrics["steps_taken"] == 1 and metrics["first_step_ratio_dev"] == 0.0
    assert response_logprob(mixed.policy, groups[0], 0) > before  # reward 1.0 rises, as in float32
    assert all(p.dtype == torch.float32 for p in mixed.policy.parameters())
    moments = [v for state in mixed.optimizer.state.values() for k, v in state.items() if k != "step"]
    assert moments and all(m.dtype == torch.float32 for m in moments)
    with pytest.raises(ValueError, match="compute_dtype"):
        LearnerSettings(compute_dtype="float16")
