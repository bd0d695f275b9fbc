"""Time split of a training iteration and learner throughput against a bare forward+backward (issue 6).

Part 1, a real short run: the job's pieces are built exactly as `qsgrpo.run.run_training` builds
them (toy policy, hard samples, in-process engine, buffer, learner, rollout worker; the policy and
its hard subset pinned first, bench.common.pinned_policy) and
`qsgrpo.loop.train` runs `--iterations` iterations; the per-iteration metrics it writes
(time_rollout, time_logprobs, time_update, time_weight_push) are split further by timers wrapped
around the pieces, without changing what runs:
    rollout        = engine sampling + scoring + search/group bookkeeping   (time_rollout)
      engine       = wall time of `engine.sample` calls (bench.common.TimedEngine)
      scoring      = wall time of the reward calls (the worker's reward function, wrapped)
    ref log-probs  = learner.ref_logprobs      (includes collating the groups' batches, which the
                                                update reuses; the old log-probs come from the update's
                                                first forward pass, learner.update(old=None))
    optimiser      = AdamW `optimizer.step`    forward/backward = time_update - optimiser
                                                (includes gradient clipping)
    weight push    = time_weight_push (export + engine reload + prefix-cache reset)
The first iteration is reported separately (first-call costs); the table shows the mean of the rest.

Part 2, side by side on the last iteration's groups (the same token tensors): a fresh learner on
the same SFT weights runs ref log-probs and one update (as the loop does: old log-probs from its
first forward pass), and a bare forward+backward of the same model (plain next-token cross-entropy
over the same padded batches, group by group, no optimiser) runs on the same batches, once per
optimiser step the update takes (`optim.updates_per_iteration`, 1 by default), so both sides make
the same passes, in the same precision (`optim.compute_dtype`); `--repeats` alternating rounds,
medians. The bare passes' batches are collated before any timing, as the update's are (it reuses
the reference pass's), so the update-only ratio times passes alone on both sides and the
ref+update ratio also charges the learner its collation. Tokens = the batch's padded
prompt+response positions per pass, on every side; rates count them per pass times passes. Passes
that run each group's prompt once run fewer positions (P + G*T, `prompt_once_positions_per_pass`),
so their rates are the batch's tokens per second, not positions the model ran.
Reported: learner tokens/s (update only, and ref+update) as ratios to the bare forward+backward
(target >= 0.7). The learner runs each group's prompt once (learner.model.group_logprobs), the bare
pass runs the padded rows, so a ratio above 1 is that saving; a third side, the same bare pass with
the prompt run once (`bare_prompt_once`), gives the learner's own overhead, like for like: a third
target row since 2026-12-24 (a review: the first two credit the learner with positions it never
runs, so only this one says whether its overhead is within the target).

Prints tables and writes JSON (default bench/results/learner.json, shape in bench/common.py).
Usage: python bench/bench_learner.py [--preset default] [--iterations 3] [--set key=value ...]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import (Run, Stopwatch, TimedEngine, format_table, machine_line, pinned_overrides,  # noqa: E402
                          pinned_policy, ratio, set_threads, target, targets_table)

PHASES = ("rollout", "engine", "scoring", "ref_logprobs", "forward_backward", "optimizer", "weight_push", "iteration")


def iteration_split(metrics: dict, watches: dict[str, float]) -> dict[str, float]:
    """One iteration's phases (module docstring) from its metrics row and the timer deltas."""
    return {"rollout": metrics["time_rollout"], "engine": watches["engine"], "scoring": watches["scoring"],
            "ref_logprobs": watches["ref_logprobs"],
            "forward_backward": metrics["time_update"] - watches["optimizer"], "optimizer": watches["optimizer"],
            "weight_push": metrics["time_weight_push"], "iteration": metrics["time_iteration"]}


def mean_split(splits: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.mean(s[k] for s in splits) for k in PHASES}


def padded_tokens(groups) -> int:
    """Positions a teacher-forced pass over the groups processes: per group G x (prompt + longest response)."""
    return sum(len(g.responses) * (len(g.prompt_ids) + max(len(r) for r in g.responses)) for g in groups)


def prompt_once_tokens(groups) -> int:
    """Positions the learner's pass processes (learner.model.group_logprobs): per group the prompt
    once, then G x longest response."""
    return sum(len(g.prompt_ids) + len(g.responses) * max(len(r) for r in g.responses) for g in groups)


def bare_batches(groups, pad_id: int, device) -> tuple[list, list]:
    """The bare passes' inputs, collated and moved once, before any timing (the learner's update also
    reuses the batches its reference pass collated): right-padded rows, and each group's prompt once."""
    from learner.model import collate, collate_group

    padded = [collate([g.prompt_ids] * len(g.responses), g.responses, pad_id).to(device) for g in groups]
    return padded, [collate_group(g.prompt_ids, g.responses, pad_id).to(device) for g in groups]


def bare_forward_backward(model, batches) -> None:
    """Next-token cross-entropy over the same right-padded batches as the learner, then backward; no step."""
    import torch.nn.functional as F

    model.zero_grad(set_to_none=True)
    for batch in batches:
        logits = model(input_ids=batch.input_ids, attention_mask=batch.attention_mask).logits
        targets = batch.input_ids[:, 1:].masked_fill(batch.attention_mask[:, 1:] == 0, -100)
        loss = F.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]).float(), targets.reshape(-1))
        (loss / len(batches)).backward()
    model.zero_grad(set_to_none=True)


def bare_prompt_once(model, group_batches) -> None:
    """The same cross-entropy and backward as `bare_forward_backward`, each group's prompt run once
    as the learner runs it (learner.model.group_logprobs): the learner's own overhead, for reading."""
    from learner.model import group_logprobs

    model.zero_grad(set_to_none=True)
    for batch in group_batches:
        values, mask = group_logprobs(model, batch)
        (-(values * mask).sum() / mask.sum() / len(group_batches)).backward()
    model.zero_grad(set_to_none=True)


def build_run(job):
    """(job pieces) built as qsgrpo.run.run_training builds them, with timers wrapped around them."""
    from qsgrpo.run import prepare_job

    p = prepare_job(job)
    model_dir, tokenizer, engine, hard, rollouts, learner = p.model_dir, p.tokenizer, p.engine, p.hard, p.rollouts, p.learner
    watches = {k: Stopwatch() for k in ("scoring", "ref_logprobs", "optimizer")}
    worker = rollouts.worker
    if not hasattr(worker, "_reward"):
        raise RuntimeError("actor.worker.RolloutWorker no longer has `_reward`; update the scoring timer here")
    worker._reward = watches["scoring"].wrap(worker._reward)  # time the reward calls, nothing else changes
    timed = TimedEngine(worker.engine)
    worker.engine = timed
    learner.ref_logprobs = watches["ref_logprobs"].wrap(learner.ref_logprobs)
    learner.optimizer.step = watches["optimizer"].wrap(learner.optimizer.step)
    captured = {}
    update = learner.update

    def capture(groups, old, ref):
        captured["groups"] = list(groups)
        return update(groups, old, ref)

    learner.update = capture
    return model_dir, tokenizer, engine, hard, rollouts, learner, watches, timed, captured


def real_run(job) -> dict:
    """`--iterations` iterations of qsgrpo.loop.train with the phase timers; per-iteration splits."""
    from policy.tokenizer import special_ids
    from qsgrpo.loop import train

    model_dir, tokenizer, engine, hard, rollouts, learner, watches, timed, captured = build_run(job)
    if rollouts.buffer is not None:
        rollouts.buffer.clear()
    splits, last = [], {"engine": 0.0, **{k: 0.0 for k in watches}}

    def on_iteration(step: int, metrics: dict) -> None:
        now = {"engine": timed.sample_s, **{k: w.seconds for k, w in watches.items()}}
        splits.append({**iteration_split(metrics, {k: now[k] - last[k] for k in now}),
                       "tokens_generated": metrics["tokens_generated"], "update_tokens": metrics.get("tokens")})
        last.update(now)

    result = train(job, rollouts, learner, hard, tokenizer, on_iteration=on_iteration)
    engine.close()
    return {"state": result["state"], "model_dir": str(model_dir), "hard_samples": len(hard), "splits": splits,
            "groups": captured["groups"], "pad_id": special_ids(tokenizer)["pad"]}


def side_by_side(job, model_dir: str, groups, pad_id: int, repeats: int) -> dict:
    """Learner (ref + update, old log-probs from its first pass) vs bare forward+backward on the same
    groups, alternating, medians."""
    from learner.learner import pass_precision
    from learner.model import load_policy
    from qsgrpo.local import build_learner

    groups = [replace(g, version=None) for g in groups]
    learner = build_learner(job, model_dir)
    bare_model = load_policy(model_dir).to(learner.device).train(False)  # the same device as the learner's

    def timed(fn) -> float:
        """One reading of `fn`'s seconds (a fresh Stopwatch: CUDA synchronised around the call)."""
        watch = Stopwatch()
        watch.wrap(fn)()
        return watch.seconds

    padded, once_batches = bare_batches(groups, pad_id, learner.device)
    passes = range(job.optim.updates_per_iteration)  # as many passes as the update's steps

    def bare(fn, batches) -> None:  # in the learner's precision, so bfloat16 is compared with bfloat16
        with pass_precision(job.optim.compute_dtype, learner.device):
            for _ in passes:
                fn(bare_model, batches)

    logp_s, update_s, bare_s, once_s = [], [], [], []
    for _ in range(repeats):
        ref = []
        logp_s.append(timed(lambda: ref.extend(learner.ref_logprobs(groups))))
        update_s.append(timed(lambda: learner.update(groups, None, ref)))
        bare_s.append(timed(lambda: bare(bare_forward_backward, padded)))
        once_s.append(timed(lambda: bare(bare_prompt_once, once_batches)))
    tokens = padded_tokens(groups)
    update, once = statistics.median(update_s), statistics.median(once_s)
    return {"device": str(learner.device), "tokens_per_pass": tokens, "prompt_once_positions_per_pass": prompt_once_tokens(groups),
            "groups": len(groups), "responses": sum(len(g.responses) for g in groups),
            **throughputs(tokens, statistics.median(logp_s), update, statistics.median(bare_s),
                          passes=job.optim.updates_per_iteration),
            "bare_prompt_once_s": once,
            "bare_prompt_once_tokens_per_s": ratio(tokens * job.optim.updates_per_iteration, once),
            "update_over_bare_prompt_once": ratio(once, update),
            "learner_over_bare_prompt_once": ratio(once, statistics.median(logp_s) + update),
            "logprob_runs_s": logp_s, "update_runs_s": update_s, "bare_runs_s": bare_s, "bare_prompt_once_runs_s": once_s}


def throughputs(tokens: int, logprobs_s: float, update_s: float, bare_s: float, passes: int = 1) -> dict:
    """Trained tokens/s of the learner's update, of its whole phase (log-probs + update) and of the bare
    passes, and ratios: `passes` forward+backward passes of `tokens` each (one per optimiser step) on
    both sides; the reference log-probs are one pass more, counted as time only."""
    trained = tokens * passes
    update_rate, full_rate, bare_rate = ratio(trained, update_s), ratio(trained, logprobs_s + update_s), ratio(trained, bare_s)
    return {"logprobs_s": logprobs_s, "update_s": update_s, "bare_s": bare_s,
            "update_tokens_per_s": update_rate, "learner_tokens_per_s": full_rate, "bare_tokens_per_s": bare_rate,
            "update_over_bare": ratio(update_rate, bare_rate), "learner_over_bare": ratio(full_rate, bare_rate)}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--cache-dir", help="toy policy cache (default: JobConfig's policy.cache_dir)")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--mode", default="qs_grpo", choices=("qs_grpo", "grpo"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more JobConfig overrides")
    parser.add_argument("--out", help="JSON path (default bench/results/learner.json)")
    return parser.parse_args(argv)


def job_config(args, out_dir: str, pinned: dict | None = None):
    from qsgrpo.cli import parse_overrides_or_exit
    from qsgrpo.config import load_config

    overrides = {"policy.preset": args.preset, "iterations": args.iterations, "mode": args.mode,
                 "out_dir": out_dir, "evaluate": False, "checkpoint_every": 10_000, "name": "bench-learner",
                 **(pinned_overrides(pinned) if pinned else {})}
    if args.cache_dir:
        overrides["policy.cache_dir"] = args.cache_dir
    overrides.update(parse_overrides_or_exit(args.set, "bench/bench_learner.py"))
    return load_config(overrides=overrides)


def main(argv=None) -> None:
    args = parse_args(argv)
    set_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="bench-learner-") as tmp:
        pinned = pinned_policy(job_config(args, tmp), Path(tmp) / "hard.jsonl")
        job = job_config(args, tmp, pinned)
        run = Run("learner", {**vars(args), "job": job.model_dump()})
        real = real_run(job)
        sbs = side_by_side(job, real["model_dir"], real["groups"], real["pad_id"], args.repeats)
    splits = real["splits"]
    results = {"hard_samples": real["hard_samples"], "first_iteration": splits[0],
               "steady_mean": mean_split(splits[1:] or splits), "iterations": splits, "side_by_side": sbs}
    targets = [target("learner update tokens/s / bare forward+backward", sbs["update_over_bare"], 0.7),
               target("learner (ref log-probs + update) tokens/s / bare forward+backward",
                      sbs["learner_over_bare"], 0.7),
               target("learner (ref log-probs + update) / bare forward+backward run the same way (each prompt "
                      "once; like for like)", sbs["learner_over_bare_prompt_once"], 0.7)]
    path = run.finish(results, targets, args.out)
    print(report(run.payload(results, targets)))
    print(f"wrote {path}")


def report(payload: dict) -> str:
    r = payload["results"]
    steady, first = r["steady_mean"], r["first_iteration"]
    names = {"engine": "  engine sampling (in rollout)", "scoring": "  reward scoring (in rollout)"}
    rows = [[names.get(k, k), steady[k], ratio(steady[k], steady["iteration"]), first[k]] for k in PHASES]
    text = format_table(["phase (s)", "mean of later iterations", "share", "first iteration"], rows)
    s = r["side_by_side"]
    rows2 = [["bare forward+backward", s["bare_s"], s["bare_tokens_per_s"], 1.0],
             ["learner update (fwd+bwd+clip+AdamW)", s["update_s"], s["update_tokens_per_s"], s["update_over_bare"]],
             ["learner ref log-probs + update", s["logprobs_s"] + s["update_s"], s["learner_tokens_per_s"],
              s["learner_over_bare"]]]
    if "bare_prompt_once_s" in s:
        rows2.insert(1, ["bare forward+backward, prompt once per group", s["bare_prompt_once_s"],
                         s["bare_prompt_once_tokens_per_s"], ratio(s["bare_s"], s["bare_prompt_once_s"])])
    text += "\n\n" + format_table(["same batch", "seconds", "tokens/s", "ratio to bare"], rows2)
    text += f"\n{s['groups']} groups, {s['responses']} responses, {s['tokens_per_pass']} padded tokens per pass"
    if "bare_prompt_once_s" in s:
        text += (f"; the learner's passes run each group's prompt once: {s['prompt_once_positions_per_pass']} "
                 f"positions per pass; against the bare pass run the same way, update "
                 f"{s['update_over_bare_prompt_once']:.3f}, ref log-probs + update "
                 f"{s['learner_over_bare_prompt_once']:.3f}")
    return text + "\n\n" + targets_table(payload["targets"]) + "\n" + machine_line(payload["machine"])


if __name__ == "__main__":
    main()
