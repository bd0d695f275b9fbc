"""Per-iteration group metrics (qsgrpo/metrics.py)."""
from actor.groups import Group, GroupMember
from qsgrpo.metrics import group_metrics


def _member(reward: float, length: int = 1) -> GroupMember:
    return GroupMember((1,) * length, f"r{reward}", reward, (0.0,) * length, "roll", 0, 0)


def test_best_reward_is_the_group_maximum_whatever_the_member_order():
    grpo = Group("a", (1,), [_member(0.1), _member(2.1), _member(0.5)], False, "grpo", "none")
    qs = Group("b", (1,), [_member(1.0), _member(0.2)], False, "no_cache", "none")
    out = group_metrics([grpo, qs], hq_threshold=2.05)
    assert out["reward_best_mean"] == (2.1 + 1.0) / 2
    assert out["frac_groups_hq"] == 0.5
    assert out["reward_max"] == 2.1 and out["responses"] == 5
    assert abs(out["reward_mean"] - (0.1 + 2.1 + 0.5 + 1.0 + 0.2) / 5) < 1e-12


def test_clip_ratio_counts_the_responses_that_reached_the_budget():
    cut, ended = _member(0.0, length=6), _member(1.2, length=4)
    groups = [Group("a", (1,), [cut, ended, _member(0.3, length=2)], False, "grpo", "none"),
              Group("b", (1,), [_member(0.0, length=6)], False, "no_cache", "none")]
    out = group_metrics(groups, hq_threshold=2.05, max_tokens=6)
    assert out["clip_ratio"] == 2 / 4
    assert out["response_length_mean"] == (6 + 4 + 2 + 6) / 4
    assert "clip_ratio" not in group_metrics(groups, hq_threshold=2.05)  # no budget given, no ratio


def test_a_response_whose_eos_is_the_last_budgeted_token_ended_and_is_not_clipped():
    eos = 2
    ended = GroupMember((1,) * 5 + (eos,), "r", 1.0, (0.0,) * 6, "roll", 0, 0)  # EOS is token 6 of 6
    cut = _member(0.0, length=6)
    groups = [Group("a", (1,), [ended, cut], False, "grpo", "none")]
    assert group_metrics(groups, hq_threshold=2.05, max_tokens=6, eos_ids={eos})["clip_ratio"] == 1 / 2
    assert group_metrics(groups, hq_threshold=2.05, max_tokens=6)["clip_ratio"] == 1.0  # no EOS known
    # the engine also ends on the generation config's EOS ids (Qwen-VL's <|endoftext|> beside
    # <|im_end|>): one of those at the budget ended too (found by review: counted as cut)
    other = GroupMember((1,) * 5 + (7,), "r", 1.0, (0.0,) * 6, "roll", 0, 0)  # ends on the config's EOS, 7
    groups = [Group("a", (1,), [other, cut], False, "grpo", "none")]
    assert group_metrics(groups, hq_threshold=2.05, max_tokens=6, eos_ids={eos, 7})["clip_ratio"] == 1 / 2
    assert group_metrics(groups, hq_threshold=2.05, max_tokens=6, eos_ids={eos})["clip_ratio"] == 1.0


def test_counts_rates_and_the_search_cache_ratio_by_hand():
    """frac_hq counts r >= delta_hq (SPEC 4), format_valid r > 0 (an invalid response scores exactly 0,
    a valid one at least 0.2: SPEC 1), short groups, cache hits and top-up responses count groups and
    responses, and the hit ratio is cached prefix tokens over prefix tokens requested (issue 6)."""
    from actor.search import SearchStats

    searched = SearchStats(simulations=3, nodes=5, generated_tokens=100, cached_prefix_tokens=30, prefix_tokens=40,
                           early_stopped=True)
    groups = [Group("a", (1,), [_member(2.05), _member(0.0), _member(0.2)], True, "no_cache", "stored",
                    buffer_written=True, topup_rounds=1, topup_responses=2, search=searched),
              Group("b", (1,), [_member(1.2), _member(0.0)], False, "cache", "kept"),
              Group("c", (1,), [_member(2.1)], False, "cache", "replaced", buffer_written=True)]
    out = group_metrics(groups, hq_threshold=2.05)
    assert out["frac_hq"] == 2 / 6 and out["frac_groups_hq"] == 2 / 3  # 2.05 counts
    assert out["format_valid"] == 4 / 6
    assert (out["short_groups"], out["buffer_hits"], out["buffer_writes"], out["buffer_replaced"]) == (1, 2, 2, 1)
    assert (out["topup_responses"], out["searches"], out["search_early_stops"]) == (2, 1, 1.0)
    assert (out["search_simulations"], out["search_nodes"], out["search_generated_tokens"]) == (3.0, 5.0, 100.0)
    assert out["search_cache_hit_ratio"] == 30 / 40
    assert group_metrics(groups[1:], hq_threshold=2.05)["search_cache_hit_ratio"] == 0.0  # no search: 0, not 0/0
    grpo = group_metrics([Group("d", (1,), [_member(0.5)], False, "grpo", "none")], hq_threshold=2.05)
    assert (grpo["buffer_hits"], grpo["searches"], grpo["short_groups"]) == (0, 0, 0)


def test_early_stops_count_only_the_searches_that_stopped_early():
    from actor.search import SearchStats

    stopped = SearchStats(simulations=2, nodes=3, generated_tokens=10, cached_prefix_tokens=0, prefix_tokens=5,
                          early_stopped=True)
    ran_out = SearchStats(simulations=4, nodes=6, generated_tokens=20, cached_prefix_tokens=0, prefix_tokens=5,
                          early_stopped=False)
    groups = [Group(s, (1,), [_member(1.0)], False, "no_cache", "none", search=stats)
              for s, stats in (("a", stopped), ("b", ran_out))]
    out = group_metrics(groups, hq_threshold=2.05)
    assert (out["searches"], out["search_early_stops"], out["search_simulations"]) == (2, 1.0, 6.0)


def test_a_group_without_members_and_a_response_without_tokens_are_counted_not_fatal():
    """The loop hands every group of an iteration to `group_metrics`, a short one with no members
    included (it leaves those out of training only); an empty response has no last token to be an
    EOS, so at a budget it is neither ended by an EOS nor cut (0 tokens < max_tokens)."""
    empty = GroupMember((), "", 0.0, (), "roll", 0, 0)
    groups = [Group("a", (1,), [_member(2.1, length=4), empty], False, "grpo", "none"),
              Group("b", (1,), [], True, "no_cache", "none")]
    out = group_metrics(groups, hq_threshold=2.05, max_tokens=4, eos_ids={2})
    assert (out["groups"], out["responses"], out["reward_best_mean"], out["short_groups"]) == (2, 2, 2.1, 1)
    assert out["clip_ratio"] == 1 / 2
