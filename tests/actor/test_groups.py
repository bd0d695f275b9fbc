"""Group construction (SPEC 4-5, the appendix's three outcomes) on a scripted engine and a real buffer."""
import pytest

from actor.engine import ScoreRequest
from actor.groups import GroupConfig, build_groups, build_grpo_groups
from actor.search import SearchConfig, SearchTask
from buffer.base import BufferEntry
from buffer.memory import MemoryBuffer
from scripted_engine import CLOSE, ScriptedEngine, decode, default_scorer, reward_by_meta, s, terminal, unit

P, Q = (100, 101), (200,)
A, B = unit(11, 12), unit(13)
REWARDS = {60: 0.5, 61: 0.2, 62: 0.1, 63: 0.3, 64: 0.0, 70: 2.0, 71: 0.0, 80: 2.1, 81: 0.0, 90: 2.0}
HQ = 1.8


def t(meta, lp=-0.5, units=()):
    return s(*units, terminal(meta), lp=lp)


def text(meta, units=()):
    return decode([x for u in units for x in u] + terminal(meta))


def ids(meta, units=()):
    return [x for u in units for x in u] + terminal(meta)


def config(g=4, b=4, k=2, rollouts=4, topup_rounds=3, **sampling):
    search = SearchConfig(close_step_id=CLOSE, k=k, b=b, g=g, hq_threshold=HQ, max_tokens=64, **sampling)
    return GroupConfig(search=search, rollouts=rollouts, topup_rounds=topup_rounds)


def task(prompt=P, sample_id="x", rewards=REWARDS):
    return SearchTask(sample_id, prompt, reward_by_meta(rewards))


class RecordingBuffer(MemoryBuffer):
    """The real in-memory buffer, logging when each offer happened relative to engine calls."""

    def __init__(self, engine=None):
        super().__init__("job", threshold=HQ)
        self.engine, self.offers, self.batches = engine, [], []

    def _calls(self):
        return len(self.engine.sample_calls) if self.engine else None

    def offer(self, entry):
        ok = super().offer(entry)
        self.offers.append((entry.text, entry.reward, ok, self._calls()))
        return ok

    def offer_many(self, entries):
        self.batches.append(([e.sample_id for e in entries], self._calls()))
        return super().offer_many(entries)


def cached_entry(buffer, meta, reward, version=3, units=(), sample_id="x"):
    entry = BufferEntry(sample_id, text(meta, units), ids(meta, units), reward, version, 1.0)
    assert buffer.offer(entry)
    buffer.offers.clear()
    return buffer.get(sample_id)


def no_cache_script(mcts_reward_meta=70, root=None):
    return {
        P: root or [t(60, -0.1, [A]), t(61, -0.3), t(62, -0.2), t(63, -0.9)],
        P + tuple(A): [t(mcts_reward_meta), t(71), t(71), t(71)],
    }


@pytest.mark.parametrize("best_reward, event", [(2.0, "stored"), (HQ, "stored"), (1.5, "none")])  # r >= delta_hq
def test_no_cache_tau_star_is_mcts_best(best_reward, event):
    engine = ScriptedEngine(no_cache_script(), version=5)
    buffer = RecordingBuffer(engine)
    (group,) = build_groups(engine, buffer, [task(rewards={**REWARDS, 70: best_reward})], [None], config())
    assert group.branch == "no_cache" and not group.short and group.search.simulations == 2
    # tau*_mcts comes from A's child (not a root response); the rest are the 3 most confident roots:
    # confidences -0.1 (60), -0.2 (62), -0.3 (61); 63 (-0.9) is out despite its higher reward 0.3
    assert [m.text for m in group.members] == [text(70, [A]), text(60, [A]), text(62), text(61)]
    assert [m.source for m in group.members] == ["mcts_best", "root", "root", "root"]
    assert group.members[0].reward == best_reward and group.members[0].token_ids == tuple(ids(70, [A]))
    assert group.buffer_event == event and len(engine.sample_calls) == 2 and engine.score_calls == []
    stored = buffer.get("x")
    if event == "stored":
        assert (stored.text, stored.reward, stored.version) == (text(70, [A]), best_reward, 5) and group.buffer_written
    else:
        assert stored is None and buffer.offers == []


def test_no_cache_tau_star_is_higher_reward_root_rollout():
    root = [t(60, -0.1, [A]), t(61, -0.3), t(61, -0.3), t(61, -0.3)]  # two unique root responses
    script = no_cache_script(root=root)
    script[P] += [t(80, -0.7), t(81, -0.4)]  # the two top-up rollouts, one per round
    engine = ScriptedEngine(script)
    buffer = RecordingBuffer(engine)
    (group,) = build_groups(engine, buffer, [task(rewards={**REWARDS, 70: 1.9})], [None], config())
    # pool {tau*_mcts (1.9), 60, 61} gives a group of 3: one top-up (80, r 2.1) beats tau*_mcts,
    # leaving {60, 61} eligible (tau*_mcts is not a root response): one more round
    assert [[(r.prefix_ids, r.n) for r in c] for c in engine.sample_calls] == [
        [(P, 4)], [(P + tuple(A), 4)], [(P, 1)], [(P, 1)]]
    assert [m.text for m in group.members] == [text(80), text(60, [A]), text(61), text(81)]
    assert [m.source for m in group.members] == ["topup", "root", "root", "topup"]
    assert (group.topup_rounds, group.topup_responses, group.short) == (2, 2, False)
    assert buffer.get("x").text == text(70, [A])  # SPEC 4 writes tau*_mcts, not the top-up


def test_cache_retained_cached_response_is_tau_star_rest_by_confidence():
    engine = ScriptedEngine({P: [t(61, -0.1), t(80, -0.4), t(62, -0.2), t(63, -0.3), t(90, -0.9)]}, version=5)
    buffer = RecordingBuffer(engine)
    entry = cached_entry(buffer, 90, 2.0, units=[B])
    rewards = {**REWARDS, 80: 1.95, 90: 2.0}  # 80 is below the cache; 90 (a text without B) ties it
    (group,) = build_groups(engine, buffer, [task(rewards=rewards)], [entry], config(rollouts=5))
    assert group.branch == "cache" and group.buffer_event == "kept" and not group.buffer_written
    assert [m.text for m in group.members] == [entry.text, text(61), text(62), text(63)]
    assert [m.source for m in group.members] == ["cache", "roll", "roll", "roll"]
    assert engine.sample_calls[0][0].n == 5 and len(engine.sample_calls) == 1 and group.search is None
    # the cached response's log-probs come from teacher forcing under pi_old (version 5)
    assert engine.score_calls == [[ScoreRequest(prefix_ids=P, continuation_ids=tuple(entry.token_ids))]]
    cached = group.members[0]
    assert cached.logprobs == tuple(default_scorer(P, tuple(entry.token_ids)))
    assert cached.confidence == pytest.approx(sum(cached.logprobs) / len(cached.logprobs))
    assert (cached.version, cached.generated_version, cached.reward) == (5, 3, 2.0)
    assert buffer.offers == [] and buffer.get("x").text == entry.text


def test_a_rollout_that_beats_a_stale_cached_entry_but_not_the_buffer_is_no_replacement():
    """Found by review: the cache branch compares with B(xi) read at iteration start, but a retried
    shard's lost attempt may have stored better since; the buffer refuses the offer, and the group
    said "replaced" anyway, which `buffer_replaced` counted."""
    roll = [t(61, -0.1), t(80, -0.5), t(63, -0.2), t(63, -0.2), t(64, -0.3)]
    engine = ScriptedEngine({P: roll}, version=5)
    buffer = RecordingBuffer(engine)
    stale = cached_entry(buffer, 90, 1.9)
    assert buffer.offer(BufferEntry("x", text(91), ids(91), 2.5, 4, 2.0))  # what the lost attempt wrote
    buffer.offers.clear()
    (group,) = build_groups(engine, buffer, [task(rewards={**REWARDS, 90: 1.9})], [stale], config())
    assert buffer.offers == [(text(80), 2.1, False, 1)] and buffer.get("x").reward == 2.5
    assert group.buffer_event == "superseded" and not group.buffer_written
    assert stale.text not in [m.text for m in group.members]  # the pool still follows the iteration-start read
    from qsgrpo.metrics import group_metrics

    assert group_metrics([group], HQ)["buffer_replaced"] == 0


def _retry_script(branch):
    """(script, cached-entry maker, rewards) of a shard whose first attempt writes once."""
    if branch == "no_cache":
        return no_cache_script(), (lambda buffer: None), REWARDS
    roll = [t(61, -0.1), t(80, -0.5), t(63, -0.2), t(63, -0.2), t(64, -0.3)]  # the last one a top-up
    return {P: roll}, (lambda buffer: cached_entry(buffer, 90, 1.9)), {**REWARDS, 90: 1.9}


@pytest.mark.parametrize("branch, event", [("no_cache", "stored"), ("cache", "replaced")])
def test_a_retried_shard_counts_the_write_its_lost_attempt_made(branch, event):
    """services.ray_backend retries a dead actor's shard with the buffer read of iteration start and
    the shard's seed, so the retry draws what its lost attempt drew; when that attempt died after
    its write, the retry's offer of the same entry was refused and its group reported no write
    (`buffer_writes` and `buffer_replaced` one short; found by review). An entry equal to the offer
    but for its time of writing is now this group's write. Two attempts on one scripted engine
    each, over one real buffer."""
    from qsgrpo.metrics import group_metrics

    script, cache, rewards = _retry_script(branch)
    buffer = RecordingBuffer()
    read_at_start = cache(buffer)
    attempts = []
    for _ in range(2):  # the lost attempt, whose groups never arrive, then the retry
        engine = ScriptedEngine(script, version=5)
        (group,) = build_groups(engine, buffer, [task(rewards=rewards)], [read_at_start], config())
        attempts.append(group)
    assert [ok for *_, ok, _ in buffer.offers] == [True, False]  # the retry's offer is refused
    lost, retry = attempts
    assert (retry.buffer_event, retry.buffer_written) == (lost.buffer_event, lost.buffer_written) == (event, True)
    counts = group_metrics([retry], HQ)
    assert (counts["buffer_writes"], counts["buffer_replaced"]) == (1, int(event == "replaced"))


def test_an_equal_text_stored_by_another_version_is_not_the_groups_write():
    engine = ScriptedEngine(no_cache_script(), version=5)
    buffer = RecordingBuffer(engine)
    assert buffer.offer(BufferEntry("x", text(70, [A]), ids(70, [A]), 2.0, 4, 1.0))  # a version-4 write
    (group,) = build_groups(engine, buffer, [task()], [None], config())
    assert (group.buffer_event, group.buffer_written) == ("none", False) and buffer.get("x").version == 4


def test_a_non_finite_confidence_ranks_last_and_leaves_the_others_in_order():
    """A NaN key left `sorted`'s whole order arbitrary: with one NaN log-prob in a rollout, the group
    kept the lowest-confidence rollouts and dropped the highest (found by review)."""
    from actor.groups import GroupMember, compose

    def m(text, confidence, reward=0.1):
        return GroupMember((1,), text, reward, (confidence,), "roll", 0, 0)

    star = m("star", -2.0, reward=2.0)
    eligible = [m("a", -0.9), m("b", float("nan")), m("c", -0.1), m("d", -0.2)]
    assert [x.text for x in compose([star], eligible, 3)] == ["star", "c", "d"]
    assert [x.text for x in compose([star], eligible, 5)] == ["star", "c", "d", "a", "b"]


def test_rollout_supersedes_cache_superseded_removed_all_from_rollouts():
    roll = [t(61, -0.1), t(80, -0.5), t(63, -0.2), t(63, -0.2), t(64, -0.3)]  # last one: the top-up
    engine = ScriptedEngine({P: roll}, version=5)
    buffer = RecordingBuffer(engine)
    entry = cached_entry(buffer, 90, 1.9)
    (group,) = build_groups(engine, buffer, [task(rewards={**REWARDS, 90: 1.9})], [entry], config())
    assert group.buffer_event == "replaced" and group.buffer_written
    # replaced at once: offered right after the first rollout call, before the top-up call
    assert buffer.offers == [(text(80), 2.1, True, 1)] and len(engine.sample_calls) == 2
    assert (buffer.get("x").text, buffer.get("x").reward, buffer.get("x").version) == (text(80), 2.1, 5)
    assert [m.text for m in group.members] == [text(80), text(61), text(63), text(64)]
    assert [m.source for m in group.members] == ["roll", "roll", "roll", "topup"]
    assert entry.text not in [m.text for m in group.members] and engine.score_calls == []


def test_dedup_after_buffer_comparison():
    # a current rollout repeats the cached text; the cache is superseded by 80: the rollout copy stays
    engine = ScriptedEngine({P: [t(90, -0.1), t(80, -0.5), t(63, -0.2), t(64, -0.3)]})
    buffer = RecordingBuffer(engine)
    entry = cached_entry(buffer, 90, 1.9)
    (group,) = build_groups(engine, buffer, [task(rewards={**REWARDS, 90: 1.9})], [entry], config())
    assert [(m.text, m.source) for m in group.members] == [
        (text(80), "roll"), (text(90), "roll"), (text(63), "roll"), (text(64), "roll")]
    assert not group.short and len(engine.sample_calls) == 1


def test_dedup_of_retained_cache_and_duplicate_rollouts():
    engine = ScriptedEngine({P: [t(90, -0.1), t(61, -0.2), t(61, -0.2), t(63, -0.3), t(64, -0.4)]})
    buffer = RecordingBuffer(engine)
    entry = cached_entry(buffer, 90, 2.0)
    (group,) = build_groups(engine, buffer, [task()], [entry], config())
    # pool {cache, 90, 61, 61, 63} -> {cache, 61, 63}: one top-up (64) fills the group
    assert [(m.text, m.source) for m in group.members] == [
        (entry.text, "cache"), (text(61), "roll"), (text(63), "roll"), (text(64), "topup")]
    assert [c[0].n for c in engine.sample_calls] == [4, 1] and group.buffer_event == "kept"


@pytest.mark.parametrize("rounds", [0, 2])
def test_topup_is_bounded_and_short_group_is_flagged(rounds):
    engine = ScriptedEngine({P: [t(61)] * 4 + [t(61), t(61)] + [t(62), t(61)]})
    buffer = RecordingBuffer(engine)
    entry = cached_entry(buffer, 90, 2.0)
    (group,) = build_groups(engine, buffer, [task()], [entry], config(topup_rounds=rounds))
    expected = {0: ([4], [entry.text, text(61)]), 2: ([4, 2, 2], [entry.text, text(61), text(62)])}[rounds]
    assert [c[0].n for c in engine.sample_calls] == expected[0]  # each round asks for the shortfall
    assert [m.text for m in group.members] == expected[1]
    assert group.short and (group.topup_rounds, group.topup_responses) == (rounds, 2 * rounds)


def test_many_samples_are_batched_per_round_with_one_score_call():
    no_cache = no_cache_script(root=[t(60, -0.1, [A]), t(61, -0.3), t(61, -0.3), t(61, -0.3)])
    no_cache[P] += [t(63, -0.6)]  # x: top-up 1
    engine = ScriptedEngine({**no_cache,
                             Q: [t(61), t(62), t(62), t(62)] + [t(64)],  # y: cache kept, top-up 1
                             (300,): [t(80), t(61), t(62), t(63)],  # z: cache superseded
                             (400,): [t(61), t(62), t(63), t(64)]})  # w: no cache, root exhausted
    buffer = RecordingBuffer(engine)
    ey = cached_entry(buffer, 90, 2.0, sample_id="y")
    ez = cached_entry(buffer, 90, 1.9, units=[B], sample_id="z")
    tasks = [task(P, "x"), task(Q, "y"), task((300,), "z", {**REWARDS, 90: 1.9}), task((400,), "w")]
    groups = build_groups(engine, buffer, tasks, [None, ey, ez, None], config(temperature=0.7, top_p=0.9))
    # search, cache-branch and top-up rollouts all sample at the job's temperature and top_p
    assert {(r.temperature, r.top_p) for c in engine.sample_calls for r in c} == {(0.7, 0.9)}
    assert [[(r.prefix_ids, r.n) for r in c] for c in engine.sample_calls] == [
        [(P, 4), ((400,), 4)], [(P + tuple(A), 4)],  # the search rounds of x and w
        [(Q, 4), ((300,), 4)],  # the cache branch's rollouts
        [(P, 1), (Q, 1)],  # one top-up round for both short samples
    ]
    assert engine.score_calls == [[ScoreRequest(prefix_ids=Q, continuation_ids=tuple(ey.token_ids))]]
    assert [g.sample_id for g in groups] == ["x", "y", "z", "w"]
    assert [g.branch for g in groups] == ["no_cache", "cache", "cache", "no_cache"]
    assert [g.buffer_event for g in groups] == ["stored", "kept", "replaced", "none"]
    assert [len(g.members) for g in groups] == [4, 4, 4, 4] and not any(g.short for g in groups)
    assert groups[0].members[0].text == text(70, [A]) and groups[3].search.exhausted


def test_grpo_groups_are_plain_rollouts():
    engine = ScriptedEngine({P: [t(61), t(61), t(62), t(80)], Q: [t(60)] * 4}, version=2)
    groups = build_grpo_groups(engine, [task(P, "x"), task(Q, "y")], config(temperature=0.7, top_p=0.9).search)
    assert {(r.temperature, r.top_p) for c in engine.sample_calls for r in c} == {(0.7, 0.9)}
    assert [[(r.prefix_ids, r.n) for r in c] for c in engine.sample_calls] == [[(P, 4), (Q, 4)]]
    x, y = groups
    assert [m.text for m in x.members] == [text(61), text(61), text(62), text(80)]  # no dedup, no reordering
    assert [m.reward for m in x.members] == [0.2, 0.2, 0.1, 2.1] and len(y.members) == 4
    assert all(m.source == "roll" and m.version == 2 for g in groups for m in g.members)
    assert (x.branch, x.buffer_event, x.short, x.topup_rounds) == ("grpo", "none", False, 0)
    assert engine.score_calls == []


def test_misaligned_cache_entries_are_rejected():
    engine = ScriptedEngine({})
    buffer = RecordingBuffer(engine)
    entry = cached_entry(buffer, 90, 2.0, sample_id="other")
    with pytest.raises(ValueError):
        build_groups(engine, buffer, [task()], [entry], config())
    with pytest.raises(ValueError):
        build_groups(engine, buffer, [task()], [], config())


def test_every_branch_keeps_the_tasks_frames_for_the_learner():
    """A VLM policy's learner teacher-forces with the frames the engine sampled with (SPEC 0/6)."""
    frames = ("f-1.5.png", "f-1.0.png", "f-0.5.png", "f0.png")
    with_frames = SearchTask("x", P, reward_by_meta(REWARDS), frames)
    engine = ScriptedEngine({**no_cache_script(), Q: [t(60)] * 4}, version=5)
    buffer = RecordingBuffer(engine)
    (searched,) = build_groups(engine, buffer, [with_frames], [None], config())
    entry = cached_entry(buffer, 90, 2.0, units=[B], sample_id="y")
    engine = ScriptedEngine({Q: [t(61, -0.1), t(62, -0.2), t(63, -0.3), t(64, -0.4)]}, version=5)
    (cached,) = build_groups(engine, buffer, [SearchTask("y", Q, reward_by_meta(REWARDS), frames)], [entry], config())
    (plain,) = build_grpo_groups(ScriptedEngine({P: [t(61)] * 4}, version=2), [with_frames], config().search)
    assert (searched.branch, cached.branch, plain.branch) == ("no_cache", "cache", "grpo")
    assert searched.images == cached.images == plain.images == frames
    assert [r.images for c in engine.sample_calls for r in c] == [frames]  # the engine was sent the same frames


def test_a_phases_buffer_writes_are_one_offer_many_before_the_next_engine_call():
    """Two searched samples reach delta_hq: one offer_many after the search's two engine rounds;
    the superseding rollout of a cached sample: one more, after the cache branch's rollout call."""
    script = {**no_cache_script(), Q: [t(60, -0.1, [A]), t(61, -0.3), t(62, -0.2), t(63, -0.9)],
              Q + tuple(A): [t(70), t(71), t(71), t(71)], (300,): [t(80), t(61), t(62), t(63)]}
    engine = ScriptedEngine(script, version=5)
    buffer = RecordingBuffer(engine)
    ez = cached_entry(buffer, 90, 1.9, units=[B], sample_id="z")
    tasks = [task(P, "x"), task(Q, "y"), task((300,), "z", {**REWARDS, 90: 1.9})]
    groups = build_groups(engine, buffer, tasks, [None, None, ez], config())
    assert buffer.batches == [(["x", "y"], 2), (["z"], 3)]
    assert [g.buffer_event for g in groups] == ["stored", "stored", "replaced"]
    assert all(g.buffer_written for g in groups) and sorted(i for i, _ in buffer.items()) == ["x", "y", "z"]


def test_a_topup_rollout_that_beats_the_cache_again_is_written_in_its_round():
    """Rollout 80 (2.1) beats the cached 1.9; duplicates leave the group short; the top-up's 85 (2.3)
    beats 80 and is written in the top-up round, before anything else runs (SPEC 4: at once)."""
    engine = ScriptedEngine({P: [t(80, -0.5), t(61), t(61), t(61), t(85), t(63)]}, version=5)
    buffer = RecordingBuffer(engine)
    entry = cached_entry(buffer, 90, 1.9)
    (group,) = build_groups(engine, buffer, [task(rewards={**REWARDS, 90: 1.9, 85: 2.3})], [entry], config())
    assert buffer.batches == [(["x"], 1), (["x"], 2)]
    assert [(o[0], o[2], o[3]) for o in buffer.offers] == [(text(80), True, 1), (text(85), True, 2)]
    assert buffer.get("x").reward == 2.3 and group.buffer_event == "replaced" and group.buffer_written
