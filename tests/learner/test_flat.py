"""learner.flat: the learner's parameters in one buffer per dtype, computing the same bits."""
from __future__ import annotations

import copy

import pytest
import torch

from learner.flat import ALIGN_BYTES, flatten_parameters_, shared_spans
from learner.learner import Learner, LearnerSettings
from tests.learner.test_learner import PAD, groups_of, run_iteration, tiny_llama, weights


def test_parameters_become_aligned_views_of_one_zero_padded_buffer_per_dtype():
    model = tiny_llama(0, tied=True)
    model.model.norm.to(torch.bfloat16)
    params = list(model.parameters())
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    flats = flatten_parameters_(model)
    assert [f.dtype for f in flats] == [torch.float32, torch.bfloat16]
    assert list(model.parameters()) == params and all(a is b for a, b in zip(model.parameters(), params))
    assert model.lm_head.weight is model.model.embed_tokens.weight  # still tied: one parameter, one view
    for name, p in model.named_parameters():
        flat = flats[0] if p.dtype == torch.float32 else flats[1]
        assert p.untyped_storage().data_ptr() == flat.untyped_storage().data_ptr(), name
        assert (p.data_ptr() - flat.data_ptr()) % ALIGN_BYTES == 0 and p.is_contiguous(), name
        assert torch.equal(p, before[name]) and p.requires_grad, name
    odd = torch.nn.Linear(5, 3)  # 15 + 3 floats: each padded to 16
    torch.nn.init.constant_(odd.weight, 1.0), torch.nn.init.constant_(odd.bias, 2.0)
    [buffer] = flatten_parameters_(odd)
    assert buffer.tolist() == [1.0] * 15 + [0.0] + [2.0] * 3 + [0.0] * 13
    spans = shared_spans(model.state_dict())
    assert sorted(len(offsets) for _, offsets in spans) == [1, len(model.state_dict()) - 1]  # norm alone: bf16
    offsets = next(o for _, o in spans if len(o) > 1)
    assert offsets["lm_head.weight"] == offsets["model.embed_tokens.weight"]


def test_many_small_tensors_of_one_flat_buffer_make_one_span_and_offsets_keep_the_alignment():
    """The slack is per tensor: 20 Linear(5, 3) layers pad each of their 40 tensors (15 + 3 floats
    to 16 + 16), 1.5 KB of gaps in all, under 512 bytes each: still one span (one buffer on the
    wire), not 40. A span starts at a multiple of ALIGN_BYTES, so offsets keep the storage's alignment."""
    stack = torch.nn.Sequential(*[torch.nn.Linear(5, 3) for _ in range(20)])
    flatten_parameters_(stack)
    [(span, offsets)] = shared_spans(stack.state_dict())
    assert len(offsets) == 40 and span.numel() == 39 * 16 * 4 + 3 * 4  # up to the last bias's end
    big = torch.arange(32, dtype=torch.float32)
    [(_, offsets)] = shared_spans({"a": big[1:9], "b": big[9:17]})
    assert offsets == {"a": 4, "b": 36}  # the span from byte 0, not from a's byte 4


class UnflatLearner(Learner):
    flattens_parameters = False


@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("tied", [False, True])
def test_a_flat_learner_trains_bit_for_bit_as_one_with_its_own_tensors(compute_dtype, tied):
    """Same log-probs, losses, gradients' effect and weights after two iterations: the views keep
    the parameters' shapes, strides and 64-byte alignment, so every kernel computes the same bits."""
    settings = LearnerSettings(lr=1e-3, warmup_ratio=0.0, total_steps=100, compute_dtype=compute_dtype)
    made = []
    for cls in (Learner, UnflatLearner):
        policy = tiny_llama(3, tied=tied)
        made.append(cls(policy, copy.deepcopy(policy), PAD, settings))
    flat, own = made
    assert len(shared_spans(flat.policy.state_dict())) == 1 < len(shared_spans(own.policy.state_dict()))
    for _ in range(2):
        got, want = run_iteration(flat, groups_of(flat.version)), run_iteration(own, groups_of(own.version))
        assert got == want
    a, b = weights(flat.policy), weights(own.policy)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    start = weights(tiny_llama(3, tied=tied))
    assert any(not torch.equal(a[k], start[k]) for k in a)  # the two iterations did move the weights


def test_a_checkpoint_round_trip_keeps_the_learner_flat():
    """`load_state` copies into the parameters, so they stay views of the buffer (and the push one buffer)."""
    first = Learner(tiny_llama(1), tiny_llama(1), PAD, LearnerSettings(lr=1e-3, warmup_ratio=0.0, total_steps=10))
    run_iteration(first, groups_of(0))
    state = first.state()
    second = Learner(tiny_llama(2), tiny_llama(1), PAD, LearnerSettings(lr=1e-3, warmup_ratio=0.0, total_steps=10))
    second.load_state(state)
    assert len(shared_spans(second.policy.state_dict())) == 1
    a, b = weights(first.policy), weights(second.policy)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_what_the_learner_hands_out_to_be_pickled_carries_each_byte_once():
    """A pickled view carries its whole storage: the module `cpu_policy` returns (Ray sends it to the
    driver for a checkpoint) and `state()` must not hold views of the flat buffer (21x the bytes)."""
    import pickle

    learner = Learner(tiny_llama(0), tiny_llama(0), PAD, LearnerSettings())
    nbytes = sum(p.nbytes for p in learner.policy.parameters())
    assert len(pickle.dumps(learner.policy)) > 10 * nbytes  # what a flat module would cost
    assert len(pickle.dumps(learner.cpu_policy())) < 1.2 * nbytes
    assert len(pickle.dumps(learner.state()["model"])) < 1.2 * nbytes
    assert len(pickle.dumps(learner.export_weights())) < 1.2 * nbytes
