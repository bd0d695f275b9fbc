"""The learner's VLM branch: a group's frames reach the teacher-forced passes (old, ref, update), as
they reached the engine that sampled it; a text policy refuses a group with frames."""
from __future__ import annotations

import copy

import pytest
import torch

from learner.learner import Learner, LearnerSettings, TrainGroup
from tests.learner.tiny_vlm import END, IMAGE, PAD, START, processor, tiny_qwen2_vl, write_frames

PROMPT = [7, START, IMAGE, END, START, IMAGE, END, 8, 9]  # one placeholder per frame, as the actor sends it
EXPANDED = [7, START] + [IMAGE] * 6 + [END, START] + [IMAGE] * 6 + [END, 8, 9]  # 6 tokens per 56 x 84 frame
RESPONSES = [[10, 11, 12], [13, 14]]


def direct_logprobs(model, frames, with_images: bool = True) -> list[list[float]]:
    """Per response, log p(token | prompt, earlier tokens) by one unpadded forward per row."""
    from PIL import Image

    images = [Image.open(p).convert("RGB") for p in frames]
    vision = processor().image_processor(images=images, return_tensors="pt")
    out = []
    with torch.no_grad():
        for response in RESPONSES:
            prompt = EXPANDED if with_images else [7, 8, 9]
            row = torch.tensor([prompt + response])
            extra = {"pixel_values": vision["pixel_values"], "image_grid_thw": vision["image_grid_thw"],
                     "mm_token_type_ids": (row == IMAGE).long()} if with_images else {}
            logp = model(input_ids=row, **extra).logits[0].float().log_softmax(-1)
            out.append([logp[len(prompt) - 1 + j, t].item() for j, t in enumerate(response)])
    return out


@pytest.fixture
def frames(tmp_path):
    return write_frames(tmp_path)


def vlm_learner(**settings) -> Learner:
    policy = tiny_qwen2_vl()
    return Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(lr=1e-2, **settings), processor=processor())


def test_reference_logprobs_condition_on_the_frames(frames):
    learner = vlm_learner()
    group = TrainGroup(prompt_ids=PROMPT, responses=RESPONSES, rewards=[1.0, 0.0], images=tuple(frames))
    patches = []
    learner.reference.model.visual.register_forward_hook(lambda module, args, out: patches.append(args[0].shape[0]))
    (ref,) = learner.ref_logprobs([group])
    assert patches == [len(frames) * 4 * 6]  # the group's frames once (4 x 6 patches each), not once per response
    expected = direct_logprobs(learner.reference, frames)
    for i, row in enumerate(expected):
        assert ref[i, : len(row)].tolist() == pytest.approx(row, abs=1e-5)
    without = direct_logprobs(learner.reference, frames, with_images=False)
    assert max(abs(a - b) for r, w in zip(expected, without) for a, b in zip(r, w)) > 1e-3  # the frames matter


def test_an_update_uses_the_frames_and_moves_the_rewarded_response(frames):
    learner = vlm_learner()
    group = TrainGroup(prompt_ids=PROMPT, responses=RESPONSES, rewards=[1.0, 0.0], images=tuple(frames), version=0)
    before = direct_logprobs(learner.policy, frames)
    (ref,) = learner.ref_logprobs([group])
    stats = learner.update([group], None, [ref])
    after = direct_logprobs(learner.policy, frames)
    assert learner.version == 1 and learner.steps_skipped == 0 and all(torch.isfinite(torch.tensor(list(stats.values()))))
    assert sum(after[0]) > sum(before[0]) and sum(after[1]) < sum(before[1])  # advantage +1 / -1


def test_a_text_policy_refuses_a_group_with_frames(frames):
    from tests.learner.test_learner import make_learner

    learner = make_learner()  # a text policy: no processor
    with pytest.raises(ValueError, match="text-only"):
        learner.ref_logprobs([TrainGroup(prompt_ids=[7, 8], responses=[[9]], rewards=[0.0], images=tuple(frames))])


def test_a_text_checkpoint_gets_no_processor(toy_cache):
    from learner.model import vlm_processor

    assert vlm_processor(toy_cache / "tiny" / "model") is None


def test_a_vlm_group_runs_its_prompt_and_frames_once_and_equals_the_padded_rows(frames):
    """`collate_vlm_group` + `group_logprobs` (what the learner runs): the vision tower sees each frame
    once, not once per response, and values and gradients equal the padded rows' (`collate_vlm`), with
    multimodal RoPE positions, even when the model holds a stale `rope_deltas` from an earlier call."""
    from learner.model import collate_vlm, collate_vlm_group, continuation_logprobs, group_logprobs

    model = tiny_qwen2_vl()
    patches = []
    model.model.visual.register_forward_hook(lambda module, args, out: patches.append(args[0].shape[0]))
    grouped = collate_vlm_group(processor(), PROMPT, RESPONSES, frames, PAD)
    padded = collate_vlm(processor(), [PROMPT] * len(RESPONSES), RESPONSES, [frames] * len(RESPONSES), PAD)

    def run(fn, batch):
        model.zero_grad()
        model.model.rope_deltas = torch.tensor([[5]])  # as an earlier generate call could leave it
        values, mask = fn(model, batch)
        (values * torch.arange(1, values.numel() + 1).reshape(values.shape)).sum().backward()
        return values.detach(), mask, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    group_values, group_mask, group_grads = run(group_logprobs, grouped)
    padded_values, padded_mask, padded_grads = run(continuation_logprobs, padded)
    per_frame = 4 * 6  # a 56 x 84 frame is 4 x 6 patches of 14
    assert patches == [len(frames) * per_frame, len(RESPONSES) * len(frames) * per_frame]
    assert torch.equal(group_mask, padded_mask)
    assert torch.allclose(group_values, padded_values, atol=1e-5)
    assert set(group_grads) == set(padded_grads) and any("visual" in n for n in group_grads)
    for name, grad in group_grads.items():  # float rounding of another batch shape, relative to the scale
        scale = padded_grads[name].abs().max()
        assert (grad - padded_grads[name]).abs().max() <= 1e-5 * scale, name


def test_a_vlm_group_without_frames_takes_text_positions_whatever_the_model_last_saw():
    """A frameless sample of a VLM policy: plain 0..L-1 positions, not a stale multimodal delta."""
    from learner.model import collate_vlm_group, group_logprobs

    model = tiny_qwen2_vl()
    model.model.rope_deltas = torch.tensor([[5]])
    with torch.no_grad():
        values, _ = group_logprobs(model, collate_vlm_group(processor(), [7, 8, 9], RESPONSES, (), PAD))
        model.model.rope_deltas = None
        for b, response in enumerate(RESPONSES):
            logp = model(input_ids=torch.tensor([[7, 8, 9] + response])).logits[0].log_softmax(-1)
            expected = [logp[2 + j, t].item() for j, t in enumerate(response)]
            assert values[b, : len(response)].tolist() == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("family", ["qwen2_5_vl", "qwen3_vl"])
def test_the_other_qwen_vl_position_rules_give_a_group_the_padded_rows_values(frames, family):
    """Qwen2.5-VL (windowed vision attention) and Qwen3-VL (deepstack features, interleaved
    multimodal RoPE) through the learner's group path: the padded rows' values, a stale
    `rope_deltas` notwithstanding."""
    from learner.model import collate_vlm, collate_vlm_group, continuation_logprobs, group_logprobs, shares_prompts
    from tests.learner.tiny_vlm import tiny_qwen_vl_family

    model, vlm = tiny_qwen_vl_family(family)
    assert shares_prompts(model.config)
    with torch.no_grad():
        model.model.rope_deltas = torch.tensor([[5]])
        grouped, _ = group_logprobs(model, collate_vlm_group(vlm, PROMPT, RESPONSES, frames, PAD))
        model.model.rope_deltas = None
        padded, _ = continuation_logprobs(model, collate_vlm(vlm, [PROMPT] * 2, RESPONSES, [frames] * 2, PAD))
    assert torch.allclose(grouped, padded, atol=1e-5)


def test_an_iteration_processes_a_groups_frames_once_and_keeps_nothing_after_the_update(frames, monkeypatch):
    """The reference pass's batches serve the update over the same groups (matched by content, as
    Ray delivers them anew); other groups, or the next iteration, are processed afresh."""
    import learner.model

    calls = []
    expand = learner.model._expand_frames
    monkeypatch.setattr(learner.model, "_expand_frames", lambda *a: calls.append(1) or expand(*a))
    vlm = vlm_learner()
    group = TrainGroup(prompt_ids=PROMPT, responses=RESPONSES, rewards=[1.0, 0.0], images=tuple(frames), version=0)
    (ref,) = vlm.ref_logprobs([group])
    vlm.update([copy.deepcopy(group)], None, [ref])  # equal content, another object
    assert len(calls) == 1
    other = TrainGroup(prompt_ids=PROMPT, responses=[[10, 11, 13], [13, 15]], rewards=[0.0, 1.0],
                       images=tuple(frames), version=1)
    twin = copy.deepcopy(vlm)
    (ref,) = vlm.ref_logprobs([group])
    vlm.update([other], None, [ref])  # not the groups of the kept batches: its own rows
    assert len(calls) == 3 and vlm._kept is None
    twin.update([other], None, [ref])  # the same step with nothing kept
    for (name, a), b in zip(vlm.policy.named_parameters(), twin.policy.parameters()):
        assert torch.equal(a, b), name
    vlm.ref_logprobs([group])
    assert len(calls) == 5  # nothing was kept past the update


def test_a_frame_expands_by_its_size_with_one_processor_call_per_size(vlm_policy, tmp_path, monkeypatch):
    """Idefics3 with image splitting: a frame's tokens depend on its size (the tiles it is cut into).
    The expansion runs the processor once per distinct size, not once per frame, and every frame
    gets what the processor makes of that frame alone."""
    import numpy as np
    from PIL import Image
    from transformers import AutoTokenizer
    from transformers.models.idefics3 import Idefics3Processor
    from transformers.models.idefics3.image_processing_pil_idefics3 import Idefics3ImageProcessorPil

    import learner.model
    from learner.model import collate_vlm_group

    model_dir, _ = vlm_policy
    splitting = Idefics3ImageProcessorPil(size={"longest_edge": 112}, max_image_size={"longest_edge": 56},
                                          do_image_splitting=True)
    idefics = Idefics3Processor(image_processor=splitting, tokenizer=AutoTokenizer.from_pretrained(model_dir),
                                image_seq_len=4)
    rng = np.random.default_rng(0)
    frames = []
    for i, (h, w) in enumerate([(56, 84), (20, 200), (56, 84), (20, 200)]):  # two sizes, four different frames
        frames.append(str(tmp_path / f"frame{i}.png"))
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(frames[-1])
    alone = [learner.model._frame_tokens(idefics, Image.open(f).convert("RGB")) for f in frames]
    assert len(alone[0]) != len(alone[1])  # the sizes expand differently
    real, sizes = learner.model._frame_tokens, []
    monkeypatch.setattr(learner.model, "_frame_tokens", lambda p, frame: sizes.append(frame.size) or real(p, frame))
    image = idefics.image_token_id
    batch = collate_vlm_group(idefics, [5, image, 6, image, image, 7, image], [[8, 9]], frames, pad_id=0)
    assert batch.prefix_ids[0].tolist() == [5, *alone[0], 6, *alone[1], *alone[2], 7, *alone[3]]
    assert sorted(sizes) == [(84, 56), (200, 20)]
