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
    (ref,) = learner.ref_logprobs([group])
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
