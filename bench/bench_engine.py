"""Rollout engine throughput, the search's throughput against plain sampling, prefix-cache reuse (issue 6).

One in-process `VLLMEngine` over the toy SFT policy (`--preset default`, reused from JobConfig's
`policy.cache_dir` or built there; `--model DIR` for any other HF-layout policy), configured as a
job configures it (qsgrpo.local.engine_config; but `max_num_seqs` at least `--prefixes` x `--n`, so
the random-prefix call runs as one batch), and measured side by side in one run:

  - "random prefixes" (the original measurement): `--prefixes` random-token prefixes of
    `--prefix-len` x `--n` continuations in one `sample()` call, temperature 1, up to `--max-tokens`
    tokens; median tokens/s of `--repeats` calls after a warm-up call, each call after a reset of
    the engine's prefix cache (so no call reuses an earlier call's prefill, as no training
    iteration does after its weight push). Plus the prefix-cache hit ratio of 8 continuations of
    one fresh prefix, whose ceiling is
    7 * floor((L - 1) / block) * block / (8 * L) (the first continuation computes the prefix; hits
    come in whole KV blocks).
  - "search vs plain" on `--samples` real prompts of the toy train split: the MCTS of SPEC 3
    (actor.search.search_many, the job's K, B, D, G, delta_hq and sampling settings, real rewards)
    against plain batched sampling of B continuations per prompt in one call (what GRPO's rollout
    does, actor.groups). Generated tokens/s of each (wall clock of the whole search: engine calls,
    reward scoring and tree bookkeeping; the plain round scores nothing, so the ratio charges the
    search for its rewards), their ratio (target >= 0.8), the search's time split, its
    engine calls and batch sizes, and its prefix-cache hit ratio = cached prefix tokens / prefix
    tokens requested (target >= 0.8). Rounds alternate plain, search, plain, ... `--repeats`
    times; the ratio of the medians is reported. Neither side's requests carry a seed (they draw
    from the engine's), as neither a job's rollouts nor the search's do: a seeded request takes
    vLLM's per-request generator path, slower, and before 2026-12-24 only the plain side did.

Prints tables and writes JSON (default bench/results/engine.json, shape in bench/common.py).
Usage: python bench/bench_engine.py [--preset default] [--model DIR] [--samples 8] [--repeats 3]
"""
from __future__ import annotations

import argparse
import random
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import (Run, Stopwatch, TimedEngine, format_table, machine_line, ratio, set_threads,  # noqa: E402
                          target, targets_table, toy_policy)


def random_prefixes(count: int, length: int, vocab: int, special: set[int], seed: int) -> list[tuple[int, ...]]:
    rng = random.Random(seed)
    plain = [i for i in range(vocab) if i not in special]
    return [tuple(rng.choice(plain) for _ in range(length)) for _ in range(count)]


def throughput(engine, prefixes, n: int, max_tokens: int, repeats: int) -> dict:
    """Median generated tokens/s over `repeats` batched calls (after one warm-up call), each with an
    empty prefix cache. Unseeded, as a job's rollouts are: until 2026-12-24 each request carried a
    seed, which takes vLLM's slower per-request generator path (found by review)."""
    from actor.engine import SampleRequest

    requests = [SampleRequest(p, n=n, max_tokens=max_tokens) for p in prefixes]  # unseeded, as a job's rollouts
    engine.sample(requests[:1])
    rates, tokens = [], []
    for _ in range(repeats):
        engine.reset_prefix_cache()
        started = time.perf_counter()
        out = engine.sample(requests)
        elapsed = time.perf_counter() - started
        tokens.append(sum(len(c.token_ids) for r in out for c in r))
        rates.append(tokens[-1] / elapsed)
    return {"generated_tokens_per_s": statistics.median(rates), "rates": rates, "tokens_per_call": tokens,
            "sequences_per_call": len(prefixes) * n}


def hit_ratio_ceiling(prefix_len: int, n: int, block: int) -> float:
    """Best prefix-cache hit ratio of n continuations of one fresh prefix (whole blocks; the first computes)."""
    return (n - 1) * ((prefix_len - 1) // block * block) / (n * prefix_len)


def prefix_reuse(engine, prefix, n: int = 8) -> dict:
    from actor.engine import SampleRequest

    before = engine.stats()
    engine.sample([SampleRequest(prefix, n=n, max_tokens=8, seed=0)])
    after = engine.stats()
    requested = after.prompt_tokens - before.prompt_tokens
    cached = after.cached_prompt_tokens - before.cached_prompt_tokens
    return {"prefix_len": len(prefix), "continuations": n, "prefix_tokens_requested": requested,
            "cached_prefix_tokens": cached, "prefix_cache_hit_ratio": ratio(cached, requested),
            "hit_ratio_ceiling": hit_ratio_ceiling(len(prefix), n, engine.config.block_size)}


def search_summary(results, wall_s: float, engine: TimedEngine, scoring: Stopwatch) -> dict:
    """Throughput, time split, batching and prefix-cache counters of one `search_many` call."""
    stats = [r.stats for r in results]
    tokens = sum(s.generated_tokens for s in stats)
    cached, requested = sum(s.cached_prefix_tokens for s in stats), sum(s.prefix_tokens for s in stats)
    return {"generated_tokens": tokens, "wall_s": wall_s, "tokens_per_s": ratio(tokens, wall_s),
            "engine_s": engine.sample_s, "scoring_s": scoring.seconds,
            "tree_s": wall_s - engine.sample_s - scoring.seconds,
            "engine_tokens_per_s": ratio(tokens, engine.sample_s), "engine_calls": engine.calls,
            "batch_sizes": engine.batch_sizes, "responses": sum(len(r.omega_mcts) for r in results),
            "simulations": sum(s.simulations for s in stats), "nodes": sum(s.nodes for s in stats),
            "early_stops": sum(s.early_stopped for s in stats), "exhausted": sum(s.exhausted for s in stats),
            "cached_prefix_tokens": cached, "prefix_tokens": requested, "prefix_cache_hit_ratio": ratio(cached, requested),
            "best_reward_mean": statistics.mean(r.best.reward for r in results if r.best is not None)}


def plain_summary(outputs, wall_s: float) -> dict:
    tokens = sum(len(c.token_ids) for comps in outputs for c in comps)
    return {"generated_tokens": tokens, "wall_s": wall_s, "tokens_per_s": ratio(tokens, wall_s),
            "responses": sum(len(c) for c in outputs)}


def search_vs_plain(engine, tokenizer, samples, job, repeats: int, warmup=()) -> dict:
    """Alternating plain / search rounds on the same prompts; medians and their ratio (module docstring).

    Every round starts with an empty prefix cache, as every training iteration does (the weight push
    resets it). `warmup`: other prompts sampled once first (first-call costs)."""

    from actor.engine import SampleRequest
    from actor.search import SearchTask, search_many
    from actor.worker import RolloutWorker
    from driving.rewards import get_reward
    from policy.prompting import encode_prompt

    config = RolloutWorker(engine, None, tokenizer, job).search_config
    reward = get_reward(job.reward_name)
    prompts = [tuple(encode_prompt(tokenizer, s)) for s in samples]
    if warmup:
        engine.sample([SampleRequest(tuple(encode_prompt(tokenizer, s)), n=config.b, max_tokens=config.max_tokens)
                       for s in warmup])
    plains, searches = [], []
    for _ in range(repeats):
        requests = [SampleRequest(p, n=config.b, max_tokens=config.max_tokens, temperature=config.temperature,
                                  top_p=config.top_p) for p in prompts]  # unseeded, as the search's requests are
        engine.reset_prefix_cache()
        started = time.perf_counter()
        outputs = engine.sample(requests)
        plains.append(plain_summary(outputs, time.perf_counter() - started))
        timed, scoring = TimedEngine(engine), Stopwatch()
        tasks = [SearchTask(s.sample_id, p, scoring.wrap(lambda text, s=s: reward(text, s)))
                 for s, p in zip(samples, prompts)]
        engine.reset_prefix_cache()
        started = time.perf_counter()
        results = search_many(timed, tasks, config)
        searches.append(search_summary(results, time.perf_counter() - started, timed, scoring))
    plain_rate = statistics.median(p["tokens_per_s"] for p in plains)
    search_rate = statistics.median(s["tokens_per_s"] for s in searches)
    engine_rate = statistics.median(s["engine_tokens_per_s"] for s in searches)
    return {"samples": len(samples), "search_config": {k: getattr(config, k) for k in
                                                        ("k", "b", "d", "g", "c_puct", "hq_threshold", "max_tokens", "prior")},
            "plain_tokens_per_s": plain_rate, "search_tokens_per_s": search_rate,
            "search_engine_tokens_per_s": engine_rate,
            "search_over_plain": ratio(search_rate, plain_rate),
            "search_engine_over_plain": ratio(engine_rate, plain_rate),
            "prefix_cache_hit_ratio": ratio(sum(s["cached_prefix_tokens"] for s in searches),
                                            sum(s["prefix_tokens"] for s in searches)),
            "plain_rounds": plains, "search_rounds": searches}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default", help="toy policy preset (ignored with --model)")
    parser.add_argument("--cache-dir", help="toy policy cache (default: JobConfig's policy.cache_dir)")
    parser.add_argument("--model", help="HF-layout policy dir instead of the toy policy")
    parser.add_argument("--samples", type=int, default=8, help="prompts searched / sampled (job: samples per iteration)")
    parser.add_argument("--prefixes", type=int, default=16)
    parser.add_argument("--n", type=int, default=8)
    parser.add_argument("--prefix-len", type=int, default=200)
    parser.add_argument("--max-tokens", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch/OpenMP threads of the engine")
    parser.add_argument("--out", help="JSON path (default bench/results/engine.json)")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    set_threads(args.threads)
    from actor.vllm_engine import VLLMEngine
    from driving.datasets import load_jsonl
    from policy.tokenizer import load_tokenizer
    from qsgrpo.config import JobConfig
    from qsgrpo.local import engine_config

    job = JobConfig()
    if args.model:
        model_dir, samples = args.model, []
    else:
        built = toy_policy(args.preset, args.cache_dir)
        model_dir, samples = str(built.model_dir), load_jsonl(built.splits["train"])[: 2 * args.samples]
    config = engine_config(job).model_copy(update={"max_num_seqs": max(64, args.prefixes * args.n)})
    run = Run("engine", {"model": model_dir, "engine_config": config.model_dump(), **vars(args)})
    started = time.perf_counter()
    engine = VLLMEngine(model_dir, config)
    startup = time.perf_counter() - started
    tok = engine.tokenizer
    prefixes = random_prefixes(args.prefixes + 1, args.prefix_len, len(tok), set(tok.all_special_ids), seed=0)
    results = {"engine_startup_s": startup,
               "random_prefixes": throughput(engine, prefixes[:-1], args.n, args.max_tokens, args.repeats),
               "prefix_reuse": prefix_reuse(engine, prefixes[-1])}
    if samples:
        results["search_vs_plain"] = search_vs_plain(engine, load_tokenizer(model_dir), samples[: args.samples], job,
                                                     args.repeats, warmup=samples[args.samples:])
    engine.close()
    targets = []
    if samples:
        sv = results["search_vs_plain"]
        targets = [target("search tokens/s / plain batched tokens/s", sv["search_over_plain"], 0.8),
                   target("prefix-cache hit ratio during search", sv["prefix_cache_hit_ratio"], 0.8)]
    path = run.finish(results, targets, args.out)
    print(report(run.payload(results, targets)))
    print(f"wrote {path}")


def report(payload: dict) -> str:
    r, cfg = payload["results"], payload["config"]
    rp, pr = r["random_prefixes"], r["prefix_reuse"]
    rows = [["random prefixes: generated tokens/s", rp["generated_tokens_per_s"],
             f"{rp['sequences_per_call']} seqs x <= {cfg['max_tokens']} tokens"],
            ["random prefix: cache hit ratio", pr["prefix_cache_hit_ratio"],
             f"ceiling {pr['hit_ratio_ceiling']:.3f}, {pr['continuations']} x {pr['prefix_len']}-token prefix"]]
    if "search_vs_plain" in r:
        sv = r["search_vs_plain"]
        c = sv["search_config"]
        rows += [["plain batched sampling: tokens/s", sv["plain_tokens_per_s"], f"{sv['samples']} prompts x B={c['b']}"],
                 ["search (wall): tokens/s", sv["search_tokens_per_s"], f"K={c['k']} B={c['b']} D={c['d']}"],
                 ["search (engine calls only): tokens/s", sv["search_engine_tokens_per_s"], ""],
                 ["search / plain", sv["search_over_plain"], "target >= 0.8"],
                 ["search engine / plain", sv["search_engine_over_plain"], ""],
                 ["search prefix-cache hit ratio", sv["prefix_cache_hit_ratio"], "target >= 0.8"]]
        last = sv["search_rounds"][-1]
        rows.append(["search split (last round) engine/score/tree s",
                     f"{last['engine_s']:.2f}/{last['scoring_s']:.2f}/{last['tree_s']:.2f}",
                     f"{last['engine_calls']} engine calls, batches {last['batch_sizes']}"])
    text = format_table(["measure", "value", "note"], rows)
    if payload["targets"]:
        text += "\n\n" + targets_table(payload["targets"])
    return text + "\n" + machine_line(payload["machine"]) + f"; engine start {r['engine_startup_s']:.1f} s"


if __name__ == "__main__":
    main()
