"""A VLM policy through real vLLM on the CPU: frames reach the engine, the learner reads them as the
engine did, weight loads refresh the frames' features, and rollouts carry the frames (docs/POLICY.md,
"VLM policies"). The policy is tests/vlm_policy.py's Idefics3 on the tiny toy policy."""
from __future__ import annotations

import pytest
import torch

from actor.engine import SampleRequest, ScoreRequest
from learner.model import (collate_vlm, collate_vlm_group, continuation_logprobs, group_logprobs, load_policy,
                           state_dict_for_engine, vlm_processor)
from policy.prompting import encode_chat_prompt, prompt_inputs
from qsgrpo.config import JobConfig
from tests.vlm_policy import assert_learner_matches_engine

pytestmark = pytest.mark.heavy  # over a minute (tests/conftest.py, "Order")


@pytest.fixture(scope="module")
def processor(vlm_policy):
    return vlm_processor(vlm_policy[0])


@pytest.fixture(scope="module")
def vlm_engine(vlm_policy):
    from actor.vllm_engine import EngineConfig, VLLMEngine

    eng = VLLMEngine(vlm_policy[0], EngineConfig(max_model_len=1024, kv_cache_memory_bytes=64 << 20))
    yield eng
    eng.close()


def learner_logprobs(model, processor, prefix, frames, completions) -> list[list[float]]:
    batch = collate_vlm(processor, [prefix] * len(completions), [c.token_ids for c in completions],
                        [list(frames)] * len(completions), pad_id=processor.tokenizer.pad_token_id)
    with torch.no_grad():
        values, _ = continuation_logprobs(model, batch)
    return [values[b, : len(c.token_ids)].tolist() for b, c in enumerate(completions)]


def test_a_vlm_prompt_holds_one_placeholder_per_frame_and_the_samples_frames(vlm_policy, processor):
    _, samples = vlm_policy
    prefix, frames = prompt_inputs(samples[0], processor.tokenizer, processor)
    assert frames == tuple(samples[0].input.frames) and len(frames) == 4
    assert sum(t == processor.image_token_id for t in prefix) == 4
    assert prefix[-1] == processor.tokenizer.convert_tokens_to_ids("<|response|>")
    # the text policy's prompt convention follows the placeholders (tests/vlm_policy.py's template)
    from policy.prompting import encode_prompt

    text = encode_prompt(processor.tokenizer, samples[0])
    assert list(prefix) == [text[0], *[processor.image_token_id] * 4, *text[1:]]


def test_collate_vlm_expands_each_placeholder_as_the_processor_expands_the_whole_prompt(vlm_policy, processor):
    _, samples = vlm_policy
    prefix, frames = prompt_inputs(samples[0], processor.tokenizer, processor)
    from PIL import Image

    whole = processor(text=[encode_chat_prompt(processor, samples[0])],
                      images=[[Image.open(f).convert("RGB") for f in frames]], add_special_tokens=False)
    batch = collate_vlm(processor, [prefix], [[5, 6]], [list(frames)], pad_id=processor.tokenizer.pad_token_id)
    assert batch.input_ids[0, : int(batch.prefix_lengths[0])].tolist() == list(whole["input_ids"][0])
    assert int((batch.input_ids == processor.image_token_id).sum()) == 4 * 4  # image_seq_len 4 per frame


def test_frames_reach_vllm_and_the_learner_scores_what_the_engine_sampled(vlm_policy, processor, vlm_engine):
    model_dir, samples = vlm_policy
    prefix, frames = prompt_inputs(samples[0], processor.tokenizer, processor)
    [out] = vlm_engine.sample([SampleRequest(prefix, n=2, max_tokens=24, seed=1, images=frames)])
    [[again]] = vlm_engine.sample([SampleRequest(prefix, n=1, max_tokens=24, seed=1, images=frames)])
    [[other]] = vlm_engine.sample([SampleRequest(prefix, n=1, max_tokens=24, seed=1, images=frames[::-1])])
    assert again.token_ids == out[0].token_ids
    assert other.logprobs != out[0].logprobs  # the frames, in their order, reach the model
    # The engine runs the prompt with each frame's placeholder expanded, and counts its prefix-cache
    # hits on that: the search's hit ratio divides by this length (Completion.prompt_tokens), which a
    # division by the ids' length could push past 1.
    assert out[0].prompt_tokens > len(prefix) and len(prefix) < again.cached_tokens <= again.prompt_tokens
    model = load_policy(model_dir)
    learner = learner_logprobs(model, processor, prefix, frames, out)
    with torch.no_grad():  # the learner's own path: prompt and frames once for the group
        grouped, _ = group_logprobs(model, collate_vlm_group(processor, prefix, [c.token_ids for c in out], frames,
                                                             pad_id=processor.tokenizer.pad_token_id))
    scored = vlm_engine.score([ScoreRequest(prefix, tuple(c.token_ids), images=frames) for c in out])
    for b, c in enumerate(out):
        assert c.logprobs == pytest.approx(learner[b], abs=1e-4)
        assert c.logprobs == pytest.approx(grouped[b, : len(c.token_ids)].tolist(), abs=1e-4)
        assert scored[b] == pytest.approx(c.logprobs, abs=1e-4)


def test_a_weight_load_replaces_the_vision_features_of_frames_already_seen(vlm_policy, processor, vlm_engine):
    """vLLM caches each frame's vision features; a load must drop them (the scheduler's record
    included, else the next request fails with 'Encoder cache miss')."""
    model_dir, samples = vlm_policy
    prefix, frames = prompt_inputs(samples[1], processor.tokenizer, processor)
    request = SampleRequest(prefix, n=1, max_tokens=16, seed=3, images=frames)
    [[before]] = vlm_engine.sample([request])
    model = load_policy(model_dir)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "vision_model" in name or "connector" in name:
                p.mul_(1.5)
    try:
        vlm_engine.load_weights(state_dict_for_engine(model), version=1)
        [[after]] = vlm_engine.sample([request])
        [learner] = learner_logprobs(model, processor, prefix, frames, [after])
        assert after.logprobs == pytest.approx(learner, abs=1e-4)  # the new tower's features
        [stale] = learner_logprobs(load_policy(model_dir), processor, prefix, frames, [after])
        assert max(abs(a - b) for a, b in zip(stale, after.logprobs)) > 1e-3
    finally:
        vlm_engine.load_weights(state_dict_for_engine(load_policy(model_dir)), version=0)
    [[restored]] = vlm_engine.sample([request])
    assert restored.token_ids == before.token_ids


def test_the_engine_never_samples_an_image_placeholder_and_reports_raw_logprobs(vlm_policy, processor):
    """A policy whose head favours `<image>` still never emits it (the learner would read it as a
    frame slot); the log-probs it reports are the policy's own, placeholder mass included."""
    from actor.vllm_engine import EngineConfig, VLLMEngine

    model_dir, samples = vlm_policy
    prefix, frames = prompt_inputs(samples[2], processor.tokenizer, processor)
    model = load_policy(model_dir)
    image = processor.image_token_id
    eng = VLLMEngine(model_dir, EngineConfig(max_model_len=1024, kv_cache_memory_bytes=32 << 20))
    try:
        [[greedy]] = eng.sample([SampleRequest(prefix, n=1, max_tokens=1, temperature=0.0, seed=0, images=frames)])
        with torch.no_grad():  # <image> gets three times the greedy token's logit
            model.lm_head.weight[image] = 3.0 * model.lm_head.weight[greedy.token_ids[0]]
        [[moved]] = learner_logprobs(model, processor, prefix, frames, [greedy])
        assert moved < -2.5 < greedy.logprobs[0]  # the placeholder now holds over 90% of the first step
        eng.load_weights(state_dict_for_engine(model), version=1)
        out = eng.sample([SampleRequest(prefix, n=6, max_tokens=12, seed=5, images=frames)])[0]
        assert all(image not in c.token_ids for c in out)
        learner = learner_logprobs(model, processor, prefix, frames, out)
        for b, c in enumerate(out):
            assert c.logprobs == pytest.approx(learner[b], abs=1e-4)
            assert c.logprobs[0] < -2.0  # raw: the first token's share beside the placeholder's
    finally:
        eng.close()


def test_collate_vlm_refuses_a_placeholder_in_a_response_or_one_without_its_frame(vlm_policy, processor):
    prefix, frames = prompt_inputs(vlm_policy[1][0], processor.tokenizer, processor)
    pad, image = processor.tokenizer.pad_token_id, processor.image_token_id
    with pytest.raises(ValueError, match="image placeholder"):
        collate_vlm(processor, [prefix], [[5, image]], [list(frames)], pad_id=pad)
    text_prefix = [t for t in prefix if t != image]
    with pytest.raises(ValueError, match="image placeholder"):  # also in a batch without frames
        collate_vlm(processor, [text_prefix], [[5, image]], [[]], pad_id=pad)
    with pytest.raises(ValueError, match="prefix has 4 image tokens, row has 0 frames"):
        collate_vlm(processor, [prefix], [[5]], [[]], pad_id=pad)
    assert collate_vlm(processor, [text_prefix], [[5]], [[]], pad_id=pad).model_inputs == {}


def test_rollouts_of_a_vlm_carry_its_frames_and_the_learner_agrees_with_the_engine(vlm_policy, processor, vlm_engine):
    from actor.worker import RolloutWorker
    from buffer.memory import MemoryBuffer
    from qsgrpo.local import build_learner
    from qsgrpo.loop import to_train_group

    model_dir, samples = vlm_policy
    if vlm_engine.version != 0:
        vlm_engine.load_weights(state_dict_for_engine(load_policy(model_dir)), version=0)
    for mode in ("qs_grpo", "grpo"):
        job = JobConfig.model_validate({"mode": mode, "policy": {"model_path": str(model_dir)},
                                        "data": {"hard_split": "unused.jsonl"}, "group": {"g": 3},
                                        "search": {"k": 2, "b": 2, "max_tokens": 320}})
        buffer = MemoryBuffer(job.name, job.hq_threshold) if mode == "qs_grpo" else None
        worker = RolloutWorker(vlm_engine, buffer, processor.tokenizer, job, processor)
        groups, stats = worker.rollout(samples[:2], version=0)
        assert stats["reward_errors"] == 0 and len(groups) == 2
        for group, sample in zip(groups, samples):
            assert group.images == tuple(sample.input.frames)
            assert tuple(group.prompt_ids) == prompt_inputs(sample, processor.tokenizer, processor)[0]
        learner = build_learner(job, str(model_dir), processor.tokenizer)
        train = [to_train_group(g) for g in groups if g.members]
        assert_learner_matches_engine(groups, learner.old_logprobs(train))


@pytest.mark.skipif(torch.cuda.is_available(), reason="the CPU-only refusal")
def test_a_vlm_that_vllm_cpu_cannot_load_fails_with_a_clear_error(tmp_path):
    from actor.vllm_engine import EngineConfig, VLLMEngine
    from tests.learner.tiny_vlm import tiny_qwen2_vl

    tiny_qwen2_vl().save_pretrained(tmp_path)
    with pytest.raises(RuntimeError, match=r"vLLM could not load the VLM .* needs torchvision.* GPU machine"):
        VLLMEngine(tmp_path, EngineConfig(max_model_len=256, kv_cache_memory_bytes=16 << 20))


def test_a_vlm_engine_error_of_another_kind_is_not_blamed_on_torchvision(vlm_policy):
    from actor.vllm_engine import EngineConfig, VLLMEngine

    with pytest.raises(Exception) as caught:  # vLLM's own validation of a context the model cannot hold
        VLLMEngine(vlm_policy[0], EngineConfig(max_model_len=10**6, kv_cache_memory_bytes=16 << 20))
    assert "torchvision" not in str(caught.value) and "max_model_len" in str(caught.value)
