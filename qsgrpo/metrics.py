"""Per-iteration metrics from an iteration's groups (SPEC 4-6): flat, JSON-able, no side effects."""
from __future__ import annotations

from typing import Collection, Sequence

from actor.groups import Group


def group_metrics(groups: Sequence[Group], hq_threshold: float, max_tokens: int | None = None,
                  eos_ids: Collection[int] = ()) -> dict[str, float]:
    """Rewards of the training groups, branch and buffer counts, and summed search statistics.

    `response_length_mean` is the mean generated length of the groups' responses in tokens. With the
    job's response budget `max_tokens` (SearchConfig: it bounds a whole response), `clip_ratio` is the
    fraction of them that reached it, i.e. were cut by the budget, not ended by the policy (verl's
    response_length/clip_ratio): near 1 the budget is too small and most responses cannot score. With
    the policy's `eos_ids` (every id a generation ends on: the engine also stops on the generation
    config's, `actor.vllm_engine.eos_token_ids`), a response whose last budgeted token is one of them
    ended, so it is not counted.
    """
    rewards = [m.reward for g in groups for m in g.members]
    lengths = [len(m.token_ids) for g in groups for m in g.members]
    best = [max(m.reward for m in g.members) for g in groups if g.members]  # grpo groups are in sampling order
    searches = [g.search for g in groups if g.search is not None]
    out: dict[str, float] = {
        "groups": len(groups),
        "responses": len(rewards),
        "reward_mean": _mean(rewards),
        "reward_max": max(rewards, default=0.0),
        "reward_best_mean": _mean(best),
        "frac_hq": _mean([float(r >= hq_threshold) for r in rewards]),
        "frac_groups_hq": _mean([float(r >= hq_threshold) for r in best]),
        "format_valid": _mean([float(r > 0) for r in rewards]),
        "response_length_mean": _mean(lengths),
        "short_groups": sum(g.short for g in groups),
        "buffer_hits": sum(g.branch == "cache" for g in groups),
        "buffer_writes": sum(g.buffer_written for g in groups),
        "buffer_replaced": sum(g.buffer_event == "replaced" for g in groups),
        "topup_responses": sum(g.topup_responses for g in groups),
        "searches": len(searches),
    }
    for key in ("simulations", "nodes", "generated_tokens", "cached_prefix_tokens", "prefix_tokens"):
        out[f"search_{key}"] = float(sum(getattr(s, key) for s in searches))
    if max_tokens is not None:
        ended = [bool(m.token_ids) and m.token_ids[-1] in eos_ids for g in groups for m in g.members]
        out["clip_ratio"] = _mean([float(n >= max_tokens and not e) for n, e in zip(lengths, ended)])
    out["search_early_stops"] = float(sum(s.early_stopped for s in searches))
    out["search_cache_hit_ratio"] = (
        out["search_cached_prefix_tokens"] / out["search_prefix_tokens"] if out["search_prefix_tokens"] else 0.0)
    return out


def _mean(xs: Sequence[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else 0.0
