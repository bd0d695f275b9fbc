"""The search probe of issue 6 (items 2 and 3): the SPEC 3 search against direct sampling at equal tokens.

At one policy (the SFT policy in bench/experiment.py) and on a set of hard samples:
  - a pool of direct root samples per sample (`direct_pool`); its first G are GRPO's group;
  - for each entry of VARIANTS, the MCTS with early stopping off (so every variant spends its whole
    budget), and the direct samples that fit in the tokens that search generated for the same
    sample ("equal tokens", `equal_token_prefix`);
  - per method: tokens and responses per sample, mean best reward, and the fraction of samples with
    a response >= delta for each threshold (`method_row`); the shape of the trees (`tree_shape`);
  - `reasoning_variance`: how much of the reward's variance the reasoning explains — answers
    resampled after fixed full reasonings, between- vs within-reasoning sums of squares. A search
    over reasoning steps can only beat direct sampling if this share is large.
The variant "every unit a node" is NOT SPEC 3: the opt-in `search.expansion = "every_unit"`
(actor/tree.py) inserts every complete unit of a suffix as a node (SPEC 3 adds only the first).
"""
from __future__ import annotations

import statistics
import time
from dataclasses import replace

VARIANTS = {  # search settings tried at the SFT policy (issue 6 item 3); "spec" is SPEC 3's
    "spec (K=6, B=8, geometric prior)": {},
    "sequence prior": {"prior": "sequence"},
    "narrow and deep (K=12, B=4)": {"k": 12, "b": 4},
    "exploit (c_puct=0.25)": {"c_puct": 0.25},
    "every unit a node (K=6, B=8; not SPEC 3)": {"expansion": "every_unit"},
}


# ----------------------------------------------------------------------------- the search probe
def found_fraction(best: list[float], threshold: float) -> float:
    """Fraction of samples whose best reward reaches `threshold`."""
    return sum(b >= threshold for b in best) / len(best) if best else 0.0


def equal_token_prefix(token_counts: list[int], budget: int) -> int:
    """How many of the direct samples, taken in order, fit in `budget` generated tokens (at least 1)."""
    used, n = 0, 0
    for t in token_counts:
        if used + t > budget:
            break
        used, n = used + t, n + 1
    return max(1, n)


def method_row(name: str, per_sample: list[dict], thresholds: list[float]) -> dict:
    best = [p["best"] for p in per_sample]
    return {"method": name, "tokens_per_sample": statistics.mean(p["tokens"] for p in per_sample),
            "responses_per_sample": statistics.mean(p["responses"] for p in per_sample),
            "best_reward_mean": statistics.mean(best),
            "found": {str(t): found_fraction(best, t) for t in thresholds}}


def paired(a: list[float], b: list[float]) -> dict:
    """Per-sample differences a - b: mean, standard error, wins / ties / losses of a."""
    diffs = [x - y for x, y in zip(a, b, strict=True)]
    se = statistics.stdev(diffs) / len(diffs) ** 0.5 if len(diffs) > 1 else None
    return {"diff_mean": statistics.mean(diffs), "diff_se": se, "wins": sum(d > 0 for d in diffs),
            "ties": sum(d == 0 for d in diffs), "losses": sum(d < 0 for d in diffs)}


def direct_pool(engine, tasks, config, n: int, seed: int) -> list[list[tuple[int, float]]]:
    """n direct root samples per task in one call: per task [(generated tokens, reward), ...]."""
    from actor.engine import SampleRequest

    requests = [SampleRequest(t.prompt_ids, n=n, max_tokens=config.max_tokens, temperature=config.temperature,
                              top_p=config.top_p, seed=seed + 1000 * i) for i, t in enumerate(tasks)]
    return [[(len(c.token_ids), t.score(c.text)) for c in comps] for t, comps in zip(tasks, engine.sample(requests))]


def tree_shape(results) -> dict:
    """What the searches looked like: root fan-out, depth of the sampled nodes, reward by depth."""
    by_depth: dict[int, list[float]] = {}
    for r in results:
        for x in r.omega_mcts:
            by_depth.setdefault(x.depth, []).append(x.reward)
    return {"root_edges_mean": statistics.mean(len(r.tree.root.edges) for r in results),
            "nodes_mean": statistics.mean(r.stats.nodes for r in results),
            "responses_by_depth": {str(d): len(v) for d, v in sorted(by_depth.items())},
            "reward_mean_by_depth": {str(d): statistics.mean(v) for d, v in sorted(by_depth.items())},
            "reward_max_by_depth_mean": {  # over the samples whose search sampled at that depth
                str(d): statistics.mean(max(x.reward for x in r.omega_mcts if x.depth == d)
                                        for r in results if any(x.depth == d for x in r.omega_mcts))
                for d in sorted(by_depth)}}


def eta_squared(samples: list[list[list[float]]]) -> float | None:
    """Between-group share of the sum of squares, pooled over samples (each sample's own mean removed).

    samples[i][k] = the rewards of the answers sampled after reasoning k of sample i."""
    between = within = 0.0
    for groups in samples:
        groups = [g for g in groups if g]
        values = [r for g in groups for r in g]
        if len(groups) < 2:
            continue
        mean = sum(values) / len(values)
        for g in groups:
            m = sum(g) / len(g)
            between += len(g) * (m - mean) ** 2
            within += sum((r - m) ** 2 for r in g)
    total = between + within
    return between / total if total > 0 else None


def reasoning_variance(engine, tasks, config, roots: int = 4, answers: int = 8, seed: int = 0) -> dict:
    """How much of the reward's variance the reasoning explains (module docstring).

    Per sample, `roots` direct samples are cut after their last `</think_step>`; `answers`
    continuations (meta-action + answer) are sampled after each cut. eta^2 = between-reasoning /
    total sum of squares (`eta_squared`); with no effect at all it is about (roots-1)/(roots*answers-1)."""
    from actor.engine import SampleRequest

    first = engine.sample([SampleRequest(t.prompt_ids, n=roots, max_tokens=config.max_tokens, temperature=config.temperature,
                                         top_p=config.top_p, seed=seed + 1000 * i) for i, t in enumerate(tasks)])
    cuts = []  # (task index, reasoning ids, reasoning text)
    for i, completions in enumerate(first):
        for c in completions:
            ids = list(c.token_ids)
            if config.close_step_id in ids and "</think_step>" in c.text:
                end = len(ids) - ids[::-1].index(config.close_step_id)
                cuts.append((i, ids[:end], c.text[: c.text.rfind("</think_step>") + len("</think_step>")]))
    outputs = engine.sample([SampleRequest(tuple(tasks[i].prompt_ids) + tuple(ids), n=answers,
                                           max_tokens=max(1, config.max_tokens - len(ids)), temperature=config.temperature,
                                           top_p=config.top_p, seed=seed + 7 + 100 * k)
                             for k, (i, ids, _) in enumerate(cuts)])
    grouped: list[list[list[float]]] = [[] for _ in tasks]
    for (i, _, text), completions in zip(cuts, outputs):
        grouped[i].append([tasks[i].score(text + c.text) for c in completions])
    spreads = [statistics.pstdev(g) for gs in grouped for g in gs if len(g) > 1]
    return {"roots": roots, "answers": answers, "reasonings": len(cuts), "eta_squared": eta_squared(grouped),
            "chance_eta_squared": (roots - 1) / (roots * answers - 1),
            "within_reasoning_std_mean": statistics.mean(spreads) if spreads else None,
            "best_answer_mean": statistics.mean(max(g) for gs in grouped for g in gs if g) if cuts else None}


def search_probe(engine, tokenizer, samples, job, thresholds: list[float]) -> dict:
    """Issue 6 items 2-3 at the SFT policy: each search variant against direct sampling (module docstring)."""
    from actor.search import SearchTask, search_many
    from actor.worker import RolloutWorker
    from driving.rewards import get_reward
    from policy.prompting import encode_prompt

    base = replace(RolloutWorker(engine, None, tokenizer, job).search_config, hq_threshold=float("inf"))
    reward = get_reward(job.reward_name)
    tasks = [SearchTask(s.sample_id, tuple(encode_prompt(tokenizer, s)), lambda text, s=s: reward(text, s))
             for s in samples]
    pool_n = max(max(v.get("k", base.k) * v.get("b", base.b) for v in VARIANTS.values()), base.g)
    started = time.perf_counter()
    pool = direct_pool(engine, tasks, base, pool_n, seed=job.seed)
    rows = [method_row(f"{base.g} direct samples (grpo's group)",
                       [{"tokens": sum(t for t, _ in p[: base.g]), "responses": base.g,
                         "best": max(r for _, r in p[: base.g])} for p in pool], thresholds)]
    variants, short = [], 0
    for name, change in VARIANTS.items():
        config = replace(base, **change)
        results = search_many(engine, tasks, config)
        searched = [{"tokens": r.stats.generated_tokens, "responses": len(r.omega_mcts), "best": r.best.reward}
                    for r in results]
        direct = []
        for p, s in zip(pool, searched):
            n = equal_token_prefix([t for t, _ in p], s["tokens"])
            short += n == len(p) and sum(t for t, _ in p) < s["tokens"]
            direct.append({"tokens": sum(t for t, _ in p[:n]), "responses": n, "best": max(r for _, r in p[:n])})
        variants.append({"variant": name, "config": {k: getattr(config, k) for k in ("k", "b", "d", "c_puct", "prior", "expansion")},
                         "paired": paired([s["best"] for s in searched], [d["best"] for d in direct]),
                         "search": method_row(f"search: {name}", searched, thresholds),
                         "direct_equal_tokens": method_row(f"direct, equal tokens to {name}", direct, thresholds),
                         "shape": tree_shape(results)})
    return {"samples": len(samples), "pool_per_sample": pool_n, "direct_pool_too_small": short,
            "thresholds": thresholds, "g_direct": rows[0], "variants": variants,
            "reasoning_variance": reasoning_variance(engine, tasks, base, seed=job.seed),
            "seconds": time.perf_counter() - started}




def probe_table(probe: dict) -> list[str]:
    th = probe["thresholds"]
    lines = ["| method | tokens / sample | responses / sample | mean best reward | "
             + " | ".join(f"found ≥ {t}" for t in th) + " |", "|---|---|---|---|" + "---|" * len(th)]
    rows = [probe["g_direct"]] + [r for v in probe["variants"] for r in (v["search"], v["direct_equal_tokens"])]
    for r in rows:
        lines.append(f"| {r['method']} | {r['tokens_per_sample']:.0f} | {r['responses_per_sample']:.1f} | "
                     f"{r['best_reward_mean']:.3f} | " + " | ".join(f"{r['found'][str(t)]:.2f}" for t in th) + " |")
    return lines


def shape_table(probe: dict) -> list[str]:
    lines = ["| variant | root edges (of B suffixes) | nodes | responses by depth | mean reward by depth |",
             "|---|---|---|---|---|"]
    for v in probe["variants"]:
        s = v["shape"]
        fmt = lambda d: ", ".join(f"{k}: {x:.2f}" if isinstance(x, float) else f"{k}: {x}" for k, x in d.items())  # noqa: E731
        lines.append(f"| {v['variant']} | {s['root_edges_mean']:.1f} (of {v['config']['b']}) | {s['nodes_mean']:.1f} | "
                     f"{fmt(s['responses_by_depth'])} | {fmt(s['reward_mean_by_depth'])} |")
    return lines


def paired_table(probe: dict) -> list[str]:
    lines = ["| variant | best reward: search - direct at equal tokens (mean ± s.e. over samples) | search wins / ties / losses |",
             "|---|---|---|"]
    for v in probe["variants"]:
        p = v["paired"]
        se = "-" if p["diff_se"] is None else f"{p['diff_se']:.3f}"
        lines.append(f"| {v['variant']} | {p['diff_mean']:+.3f} ± {se} | {p['wins']} / {p['ties']} / {p['losses']} |")
    rv = probe.get("reasoning_variance")
    if rv and rv["eta_squared"] is not None:
        lines += ["", f"Reward variance explained by the reasoning (answers resampled after {rv['reasonings']} fixed "
                  f"full reasonings, {rv['answers']} each): eta^2 = {rv['eta_squared']:.3f} (no-effect level "
                  f"{rv['chance_eta_squared']:.3f}); mean reward std among answers to one reasoning "
                  f"{rv['within_reasoning_std_mean']:.3f}."]
    return lines
