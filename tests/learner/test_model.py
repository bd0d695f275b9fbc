"""learner/model.py against per-row loops and full-logits log-softmax (no vLLM here)."""
from __future__ import annotations

import random

import pytest
import torch
from transformers import LlamaConfig, LlamaForCausalLM

from learner.model import (collate, collate_group, continuation_logprobs, group_logprobs, load_policy, save_policy,
                           shares_prompts, state_dict_for_engine, token_logprobs)

PAD = 0


@pytest.fixture(scope="module")
def model():
    config = LlamaConfig(vocab_size=97, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=16, max_position_embeddings=128,
                         initializer_range=0.3, pad_token_id=PAD, tie_word_embeddings=False)
    torch.manual_seed(0)
    return LlamaForCausalLM(config).eval()


@pytest.fixture(scope="module")
def rows():
    rng = random.Random(3)
    prefixes = [[rng.randrange(1, 97) for _ in range(n)] for n in (5, 1, 9, 3)]
    continuations = [[rng.randrange(1, 97) for _ in range(n)] for n in (4, 7, 0, 2)]
    return prefixes, continuations


def reference_row_logprobs(model, ids: list[int]) -> list[float]:
    """Unpadded single-row forward, full-vocabulary log-softmax: [0, log p(ids[1]|ids[:1]), ...]."""
    with torch.no_grad():
        logits = model(input_ids=torch.tensor([ids])).logits[0].double()
    logp = logits.log_softmax(-1)
    return [0.0] + [logp[i - 1, ids[i]].item() for i in range(1, len(ids))]


def test_collate_masks_match_a_per_row_loop(rows):
    prefixes, continuations = rows
    batch = collate(prefixes, continuations, pad_id=PAD)
    width = max(len(p) + len(c) for p, c in zip(prefixes, continuations))
    assert batch.input_ids.shape == (4, width)
    for b, (p, c) in enumerate(zip(prefixes, continuations)):
        row = p + c
        assert batch.input_ids[b].tolist() == row + [PAD] * (width - len(row))
        assert batch.attention_mask[b].tolist() == [1] * len(row) + [0] * (width - len(row))
        assert batch.response_mask[b].tolist() == [False] * len(p) + [True] * len(c) + [False] * (width - len(row))
    assert batch.prefix_lengths.tolist() == [5, 1, 9, 3]
    assert batch.continuation_lengths.tolist() == [4, 7, 0, 2]


def test_collate_rejects_empty_prefix_and_length_mismatch():
    with pytest.raises(ValueError):
        collate([[]], [[1, 2]], pad_id=PAD)
    with pytest.raises(ValueError):
        collate([[1]], [[1], [2]], pad_id=PAD)


@pytest.mark.parametrize("chunk_size", [3, 1024])
def test_token_logprobs_match_unpadded_rows(model, rows, chunk_size):
    prefixes, continuations = rows
    batch = collate(prefixes, continuations, pad_id=PAD)
    with torch.no_grad():
        out = token_logprobs(model, batch.input_ids, batch.attention_mask, chunk_size=chunk_size)
    assert out.dtype == torch.float32 and out.shape == batch.input_ids.shape
    for b, (p, c) in enumerate(zip(prefixes, continuations)):
        expected = reference_row_logprobs(model, p + c)
        n = len(expected)
        assert out[b, :n].tolist() == pytest.approx(expected, abs=1e-5)
        assert out[b, n:].abs().sum().item() == 0.0  # padding is zero
        assert out[b, 0].item() == 0.0


def test_continuation_logprobs_align_with_continuation_tokens(model, rows):
    prefixes, continuations = rows
    batch = collate(prefixes, continuations, pad_id=PAD)
    with torch.no_grad():
        values, mask = continuation_logprobs(model, batch, chunk_size=4)
    assert values.shape == mask.shape == (4, 7)
    for b, (p, c) in enumerate(zip(prefixes, continuations)):
        expected = reference_row_logprobs(model, p + c)[len(p):]
        assert mask[b].tolist() == [True] * len(c) + [False] * (7 - len(c))
        assert values[b, : len(c)].tolist() == pytest.approx(expected, abs=1e-5)
        assert values[b, len(c):].abs().sum().item() == 0.0


def test_chunked_checkpointed_gradients_equal_full_logits_gradients(model, rows):
    prefixes, continuations = rows
    batch = collate(prefixes, continuations, pad_id=PAD)
    params = [p for p in model.parameters()]

    values, mask = continuation_logprobs(model, batch, chunk_size=5)
    chunked = torch.autograd.grad((values * mask).sum(), params)

    logits = model(input_ids=batch.input_ids, attention_mask=batch.attention_mask).logits.float()
    full = logits[:, :-1].log_softmax(-1).gather(-1, batch.input_ids[:, 1:, None]).squeeze(-1)
    loss = (full * batch.response_mask[:, 1:]).sum()
    reference = torch.autograd.grad(loss, params)
    for g, r in zip(chunked, reference):
        torch.testing.assert_close(g, r, atol=1e-5, rtol=1e-4)


@pytest.fixture(scope="module")
def group():
    """One prompt and continuations of different lengths (a GRPO group)."""
    rng = random.Random(5)
    prefix = [rng.randrange(1, 97) for _ in range(11)]
    return prefix, [[rng.randrange(1, 97) for _ in range(n)] for n in (4, 1, 7, 3)]


@pytest.mark.parametrize("chunk_size", [2, 1024])
def test_group_logprobs_match_unpadded_rows_and_the_padded_batch(model, group, chunk_size):
    prefix, continuations = group
    with torch.no_grad():
        values, mask = group_logprobs(model, collate_group(prefix, continuations, PAD), chunk_size=chunk_size)
        padded, padded_mask = continuation_logprobs(model, collate([prefix] * 4, continuations, PAD))
    assert values.dtype == torch.float32 and values.shape == mask.shape == (4, 7)
    assert torch.equal(mask, padded_mask)
    torch.testing.assert_close(values, padded, atol=1e-5, rtol=0)
    for b, c in enumerate(continuations):
        assert values[b, : len(c)].tolist() == pytest.approx(reference_row_logprobs(model, prefix + c)[len(prefix):],
                                                             abs=1e-5)
        assert values[b, len(c):].abs().sum().item() == 0.0


def test_group_logprobs_gradients_equal_the_padded_batch_and_grad_off_gives_the_same_bits(model, group):
    prefix, continuations = group
    params = list(model.parameters())
    batch = collate_group(prefix, continuations, PAD)
    values, mask = group_logprobs(model, batch, chunk_size=5)
    shared = torch.autograd.grad((values * mask).sum(), params)
    padded, padded_mask = continuation_logprobs(model, collate([prefix] * 4, continuations, PAD), chunk_size=5)
    reference = torch.autograd.grad((padded * padded_mask).sum(), params)
    for g, r in zip(shared, reference):
        torch.testing.assert_close(g, r, atol=1e-5, rtol=1e-4)
    with torch.no_grad():  # the learner's old log-probs (no grad) must equal its update's pass bit for bit
        assert torch.equal(group_logprobs(model, batch, chunk_size=5)[0], values.detach())


def test_group_logprobs_run_the_prefix_once(model, group):
    """P + B*T positions reach the model, not B*(P + T) as in the padded batch."""
    prefix, continuations = group
    seen = []
    hook = model.get_input_embeddings().register_forward_hook(lambda _m, args, _out: seen.append(args[0].numel()))
    try:
        with torch.no_grad():
            group_logprobs(model, collate_group(prefix, continuations, PAD))
            shared = sum(seen)
            seen.clear()
            continuation_logprobs(model, collate([prefix] * 4, continuations, PAD))
    finally:
        hook.remove()
    assert shared == len(prefix) + 4 * 7
    assert sum(seen) == 4 * (len(prefix) + 7)


def test_group_logprobs_refuse_a_rope_rescaled_by_the_length_of_each_call():
    """HF's dynamic NTK RoPE scales by the call's length: the prefix's call (P positions) and the
    padded row (P + T) would see different positions, so the prompt-once pass is refused."""
    def llama(**rope):
        return LlamaConfig(vocab_size=97, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=2, head_dim=16, max_position_embeddings=16, **rope)

    dynamic = llama(rope_parameters={"rope_type": "dynamic", "factor": 2.0, "rope_theta": 10000.0})
    fixed = llama(rope_parameters={"rope_type": "llama3", "factor": 8.0, "rope_theta": 10000.0, "low_freq_factor": 1.0,
                                   "high_freq_factor": 4.0, "original_max_position_embeddings": 8})
    assert shares_prompts(llama()) and shares_prompts(fixed) and not shares_prompts(dynamic)
    from types import SimpleNamespace  # config stand-ins: only their RoPE settings are read
    assert not shares_prompts(SimpleNamespace(rope_parameters={"rope_type": "longrope"}))  # switches by length too
    vlm = SimpleNamespace(text_config=SimpleNamespace(rope_scaling={"type": "dynamic"}))  # a VLM's text model's
    assert not shares_prompts(vlm) and shares_prompts(SimpleNamespace(text_config=SimpleNamespace()))
    with pytest.raises(ValueError, match="dynamic"):
        group_logprobs(LlamaForCausalLM(dynamic).eval(), collate_group([1, 2], [[3]], PAD))


def test_collate_group_rejects_an_empty_prefix_or_continuation():
    with pytest.raises(ValueError, match="prefix"):
        collate_group([], [[1]], PAD)
    with pytest.raises(ValueError, match="continuations"):
        collate_group([1], [[2], []], PAD)
    with pytest.raises(ValueError, match="continuations"):
        collate_group([1], [], PAD)


def test_save_load_round_trip_and_engine_state_dict(model, tmp_path):
    from transformers import PreTrainedTokenizerFast
    from tokenizers import Tokenizer, models

    tokenizer = PreTrainedTokenizerFast(tokenizer_object=Tokenizer(models.WordLevel({"<pad>": 0, "a": 1}, unk_token="a")),
                                        pad_token="<pad>")
    save_policy(model, tokenizer, tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "model.safetensors").exists()
    assert (tmp_path / "ckpt" / "tokenizer.json").exists()
    loaded = load_policy(tmp_path / "ckpt")
    engine_sd = state_dict_for_engine(loaded)
    reference = model.state_dict()
    assert set(engine_sd) == set(reference)
    assert "lm_head.weight" in engine_sd and "model.layers.1.self_attn.q_proj.weight" in engine_sd
    for name, tensor in engine_sd.items():
        assert not tensor.requires_grad and tensor.is_contiguous()
        assert torch.equal(tensor, reference[name]), name
    assert load_policy(tmp_path / "ckpt", dtype=torch.bfloat16).lm_head.weight.dtype == torch.bfloat16


def test_vlm_collate_expands_frames_and_matches_single_row_forward(tmp_path):
    """Qwen2-VL branch: one placeholder per frame becomes h*w/merge**2 tokens; padding changes nothing.

    Only the processor's image part is used (tests/learner/tiny_vlm.py).
    """
    from learner.model import collate_vlm
    from tests.learner.tiny_vlm import END as end, IMAGE as image, START as start, processor as vlm_processor
    from tests.learner.tiny_vlm import tiny_qwen2_vl, write_frames

    vlm = tiny_qwen2_vl()
    paths = write_frames(tmp_path)
    processor = vlm_processor()
    with_frames = [7, start, image, end, start, image, end, 8, 9]
    prefixes, continuations = [with_frames, [7, 8]], [[10, 11, 12], [13]]
    batch = collate_vlm(processor, prefixes, continuations, [paths, []], pad_id=PAD)

    expanded = [7, start] + [image] * 6 + [end, start] + [image] * 6 + [end, 8, 9]
    assert batch.input_ids[0, : len(expanded) + 3].tolist() == expanded + [10, 11, 12]
    assert batch.prefix_lengths.tolist() == [len(expanded), 2]
    with torch.no_grad():
        values, mask = continuation_logprobs(vlm, batch)
        row = torch.tensor([expanded + [10, 11, 12]])
        logits = vlm(input_ids=row, pixel_values=batch.model_inputs["pixel_values"],
                     image_grid_thw=batch.model_inputs["image_grid_thw"],
                     mm_token_type_ids=(row == image).long()).logits[0].log_softmax(-1)
        text_logits = vlm(input_ids=torch.tensor([[7, 8, 13]])).logits[0].log_softmax(-1)
    expected = [logits[len(expanded) - 1 + j, t].item() for j, t in enumerate([10, 11, 12])]
    assert values[0].tolist() == pytest.approx(expected, abs=1e-5)
    assert values[1, 0].item() == pytest.approx(text_logits[1, 13].item(), abs=1e-5)
    assert mask.tolist() == [[True] * 3, [True, False, False]]
    with pytest.raises(ValueError, match="image tokens"):
        collate_vlm(processor, [with_frames], [[1]], [paths[:1]], pad_id=PAD)
