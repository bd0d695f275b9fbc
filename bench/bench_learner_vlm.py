"""The learner on a VLM policy's groups: each group's prompt and frames once, against padded rows (issue 6).

A synthetic Qwen2-VL (random weights, sizes from the flags) with Qwen's own image processor, and
`--groups` groups, each of `--g` responses of `--response-tokens` random tokens to one prompt with
`--frames` frames of `--frame-size` px (random RGB). Side by side on the same groups, `--repeats`
alternating rounds, medians:
    bare                   next-token cross-entropy + backward over the padded prompt+response rows
                           with the frames (`learner.model.collate_vlm`: every row encodes the frames
                           again), no optimiser: issue 6's baseline for the learner target
    bare, prompt once      the same cross-entropy + backward with each group's prompt and frames run
                           once, as the learner runs them (`collate_vlm_group`, `group_logprobs`):
                           the learner's own overhead, like for like (as bench_learner.py's third
                           side; added after a review found the target's baseline only padded)
    learner                `Learner.ref_logprobs` then `Learner.update(old=None)` (one AdamW step), as
                           the loop runs them: each group's prompt and frames once
                           (`collate_vlm_group`, `group_logprobs`); the update is also timed alone
    learner, padded rows   the same learner running padded rows (`share_prompts` off), as it did
                           before the prompt-once path covered VLMs
Rates count the trained (response) tokens: the learner's two passes and the bare pass's one see the
same tokens, so learner / bare is the ratio of their seconds (target >= 0.7, as for text policies in
bench_learner.py). A hook on the vision tower counts the patches each side encodes per group.

The Qwen-VL processor's video part needs torchvision, which the CPU install lacks; the learner
needs only the image part (`image_processor`, `image_token_id`), so that is what this bench holds.

Prints a table and writes JSON (default bench/results/learner_vlm.json, shape in bench/common.py);
`--doc docs/RESULTS.md` also rewrites that document's learner-vlm block from the JSON.
Usage: python bench/bench_learner_vlm.py [--frames 4] [--g 8] [--response-tokens 128] [--repeats 3] [--doc PATH]
"""
from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import Run, format_table, machine_line, ratio, set_threads, target, targets_table  # noqa: E402

PAD, START, END, IMAGE, VIDEO = 0, 1, 2, 3, 4  # the synthetic vocabulary's special ids
SIDES = ("bare", "bare_prompt_once", "learner", "learner_padded")


def synthetic_vlm(args):
    """A random Qwen2-VL of the flags' sizes (eval mode) and the image part of its processor."""
    import torch
    from transformers import Qwen2VLConfig, Qwen2VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    heads = max(1, args.hidden // 64)
    config = Qwen2VLConfig(
        text_config=dict(vocab_size=args.vocab, hidden_size=args.hidden, intermediate_size=4 * args.hidden,
                         num_hidden_layers=args.layers, num_attention_heads=heads, num_key_value_heads=heads,
                         pad_token_id=PAD, bos_token_id=None, eos_token_id=None, rope_parameters={"rope_type": "default", "rope_theta": 1e6,
                                                            "mrope_section": _mrope_section(args.hidden // heads)}),
        vision_config=dict(depth=args.vision_layers, embed_dim=args.vision_hidden, hidden_size=args.hidden,
                           num_heads=max(1, args.vision_hidden // 64), mlp_ratio=4),
        image_token_id=IMAGE, video_token_id=VIDEO, vision_start_token_id=START, vision_end_token_id=END)
    torch.manual_seed(args.seed)
    model = Qwen2VLForConditionalGeneration(config).eval()
    return model, SimpleNamespace(image_processor=Qwen2VLImageProcessorPil(), image_token_id=IMAGE)


def _mrope_section(head_dim: int) -> list[int]:
    """Qwen2-VL's split of a head's rotary half into temporal / height / width (16, 24, 24 at 128)."""
    half = head_dim // 2
    return [half // 4, (half - half // 4) // 2, half - half // 4 - (half - half // 4) // 2]


def synthetic_groups(args, frame_dir: Path):
    """`--groups` TrainGroups of random tokens, each prompt with its own `--frames` frames."""
    import numpy as np
    from PIL import Image

    from learner.learner import TrainGroup

    rng = np.random.default_rng(args.seed)
    low, high = VIDEO + 1, args.vocab
    groups = []
    for i in range(args.groups):
        frames = []
        for j in range(args.frames):
            frames.append(str(frame_dir / f"group{i}_frame{j}.png"))
            pixels = rng.integers(0, 255, (args.frame_size, args.frame_size, 3), dtype=np.uint8)
            Image.fromarray(pixels).save(frames[-1])
        prompt = rng.integers(low, high, args.prompt_tokens).tolist()
        prompt += [t for _ in frames for t in (START, IMAGE, END)] + rng.integers(low, high, 8).tolist()
        responses = [rng.integers(low, high, args.response_tokens).tolist() for _ in range(args.g)]
        groups.append(TrainGroup(prompt_ids=prompt, responses=responses, rewards=rng.random(args.g).tolist(),
                                 images=tuple(frames)))
    return groups


def bare_forward_backward(model, processor, groups) -> None:
    """Next-token cross-entropy over each group's padded rows with the frames, then backward; no step."""
    import torch.nn.functional as F

    from learner.model import collate_vlm

    model.zero_grad(set_to_none=True)
    for g in groups:
        batch = collate_vlm(processor, [g.prompt_ids] * len(g.responses), g.responses,
                            [list(g.images)] * len(g.responses), PAD)
        logits = model(input_ids=batch.input_ids, attention_mask=batch.attention_mask, **batch.model_inputs).logits
        targets = batch.input_ids[:, 1:].masked_fill(~batch.response_mask[:, 1:], -100)
        loss = F.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]).float(), targets.reshape(-1))
        (loss / len(groups)).backward()
    model.zero_grad(set_to_none=True)


def bare_prompt_once(model, processor, groups) -> None:
    """`bare_forward_backward`'s cross-entropy and backward, each group's prompt and frames run once
    as the learner runs them (`collate_vlm_group`, `group_logprobs`); no step."""
    from learner.model import collate_vlm_group, group_logprobs

    model.zero_grad(set_to_none=True)
    for g in groups:
        values, mask = group_logprobs(model, collate_vlm_group(processor, g.prompt_ids, g.responses, g.images, PAD))
        (-(values * mask).sum() / mask.sum() / len(groups)).backward()
    model.zero_grad(set_to_none=True)


def learner_pass(learner, groups) -> float:
    """What the loop runs on an iteration's groups: reference log-probs, then one update; the
    update's seconds (the rest is the reference pass)."""
    ref = learner.ref_logprobs(groups)
    started = time.perf_counter()
    learner.update(groups, None, ref)
    return time.perf_counter() - started


def side_by_side(args, model, processor, groups) -> dict:
    from learner.learner import Learner, LearnerSettings

    learner = Learner(model, copy.deepcopy(model), PAD, LearnerSettings(lr=1e-6, warmup_ratio=0.0),
                      processor=processor)
    patches: list[int] = []
    for tower in (learner.policy.model.visual, learner.reference.model.visual):
        tower.register_forward_hook(lambda module, inputs, out: patches.append(inputs[0].shape[0]))

    update_s: list[float] = []  # the learner side's update alone, round by round

    def run(side: str) -> tuple[float, int]:
        patches.clear()
        started = time.perf_counter()
        if side == "bare":
            bare_forward_backward(learner.policy, processor, groups)
        elif side == "bare_prompt_once":
            bare_prompt_once(learner.policy, processor, groups)
        else:
            learner.share_prompts = side == "learner"
            update = learner_pass(learner, groups)
            if side == "learner":
                update_s.append(update)
        return time.perf_counter() - started, sum(patches)

    for side in SIDES:  # first calls (allocator, kernels) stay out of the rounds
        run(side)
    update_s.clear()
    seconds: dict[str, list[float]] = {side: [] for side in SIDES}
    encoded: dict[str, int] = {}
    for round_ in range(args.repeats):
        for side in SIDES if round_ % 2 == 0 else SIDES[::-1]:
            elapsed, encoded[side] = run(side)
            seconds[side].append(elapsed)
    trained = sum(len(r) for g in groups for r in g.responses)
    medians = {side: statistics.median(v) for side, v in seconds.items()}
    from learner.model import collate_vlm_group

    g = groups[0]
    prompt = collate_vlm_group(processor, g.prompt_ids, g.responses, g.images, PAD).prefix_ids.shape[1]
    return {"seconds": seconds, "median_s": medians, "trained_tokens": trained,
            "tokens_per_s": {side: trained / medians[side] for side in SIDES},
            "patches_per_group_pass": {side: encoded[side] / len(groups) / (1 if side.startswith("bare") else 2)
                                       for side in SIDES},
            "prompt_positions": prompt,  # the first group's prompt, each frame expanded to its tokens
            "learner_over_bare": ratio(medians["bare"], medians["learner"]),
            "learner_padded_over_bare": ratio(medians["bare"], medians["learner_padded"]),
            "learner_over_bare_prompt_once": ratio(medians["bare_prompt_once"], medians["learner"]),
            "update_runs_s": update_s, "update_s": statistics.median(update_s),
            "update_over_bare_prompt_once": ratio(medians["bare_prompt_once"], statistics.median(update_s)),
            "prompt_once_speedup": ratio(medians["learner_padded"], medians["learner"])}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--frame-size", type=int, default=224, help="px per side (Qwen2-VL: 14 px patches, 2 x 2 merged into one token; at least 56)")
    parser.add_argument("--g", type=int, default=8, help="responses per group")
    parser.add_argument("--groups", type=int, default=2)
    parser.add_argument("--prompt-tokens", type=int, default=48, help="text tokens before the frames")
    parser.add_argument("--response-tokens", type=int, default=128)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--vision-hidden", type=int, default=256)
    parser.add_argument("--vision-layers", type=int, default=4)
    parser.add_argument("--vocab", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="JSON path (default bench/results/learner_vlm.json)")
    parser.add_argument("--doc", help="also rewrite this document's learner-vlm block (docs/RESULTS.md)")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    set_threads(args.threads)
    run = Run("learner_vlm", vars(args))
    model, processor = synthetic_vlm(args)
    with tempfile.TemporaryDirectory(prefix="bench-learner-vlm-") as tmp:
        groups = synthetic_groups(args, Path(tmp))
        results = side_by_side(args, model, processor, groups)
    results["parameters"] = sum(p.numel() for p in model.parameters())
    targets = [target("VLM learner (ref log-probs + update) tokens/s / bare forward+backward",
                      results["learner_over_bare"], 0.7),
               target("VLM learner (ref log-probs + update) / bare forward+backward run the same way (each "
                      "prompt and its frames once; like for like)", results["learner_over_bare_prompt_once"], 0.7)]
    path = run.finish(results, targets, args.out)
    payload = json.loads(path.read_text())
    print(report(payload))
    print(f"wrote {path}")
    if args.doc:
        from bench.report import VLM_BEGIN, VLM_END, render_learner_vlm, write_doc

        write_doc(Path(args.doc), render_learner_vlm(payload), VLM_BEGIN, VLM_END)
        print(f"rewrote the learner-vlm block of {args.doc}")


def report(payload: dict) -> str:
    r, c = payload["results"], payload["config"]
    names = {"bare": "bare forward+backward, padded rows",
             "bare_prompt_once": "bare forward+backward, prompt and frames once",
             "learner": "learner ref log-probs + update",
             "learner_padded": "learner ref log-probs + update, padded rows"}
    rows = [[names[side], r["median_s"][side], r["tokens_per_s"][side], ratio(r["median_s"]["bare"], r["median_s"][side]),
             r["patches_per_group_pass"][side]] for side in SIDES]
    text = format_table(["same groups", "seconds", "trained tokens/s", "ratio to bare", "patches per group pass"], rows)
    text += (f"\n{c['groups']} groups x {c['g']} responses of {c['response_tokens']} tokens, {c['frames']} frames of "
             f"{c['frame_size']} px per prompt ({r['prompt_positions']} prompt positions); {r['parameters']:,} "
             f"parameters; prompt once / padded rows: "
             f"{r['prompt_once_speedup']:.2f}x; like for like, against the bare pass with prompt and frames once: "
             f"learner {r['learner_over_bare_prompt_once']:.3f}, its update alone ({r['update_s']:.3f} s) "
             f"{r['update_over_bare_prompt_once']:.3f}")
    return text + "\n\n" + targets_table(payload["targets"]) + "\n" + machine_line(payload["machine"])


if __name__ == "__main__":
    main()
