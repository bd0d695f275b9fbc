"""Confidence-aware group construction (SPEC 4-5, the paper appendix) and the `grpo` baseline groups.

`build_groups(engine, buffer, tasks, cached, config)` builds one training group per sample. The
branch depends only on `cached[i]`, the buffer entry the caller read at iteration start:

- **no cache**: run the MCTS (actor.search, all no-cache samples together); write tau*_mcts to
  the buffer iff r >= delta_hq (`buffer.offer`). Pool = {tau*_mcts} + Omega_root; eligible for
  confidence = Omega_root.
- **cache**: no search; sample direct root rollouts Omega_roll. If the best rollout's reward is
  strictly higher than the cached one, it is offered to the buffer at once and the superseded
  cached response leaves this iteration's pool (pool = Omega_roll); otherwise pool =
  {cached} + Omega_roll. Eligible for confidence = Omega_roll only: a retained cached response
  enters only as tau*, never by confidence.

Then: deduplicate the pool and the eligible set by exact response text (after the buffer
comparison, so a rollout that repeats a superseded cached text stays); tau* = highest reward of
the pool (ties: the earlier pool entry, so tau*_mcts resp. the retained cache); the other G-1 =
the highest-confidence eligible responses other than tau* (ties: earlier first). If that gives
fewer than G, bounded top-up rounds sample more direct root rollouts (into Omega_root, resp.
Omega_roll; each round requests the shortfall) and the group is rebuilt; if still short after
`topup_rounds` rounds the smaller group is returned with `short=True`. The retained cached
response's log-probs (and so its confidence) are recomputed by teacher forcing under pi_old.

Settled points:
- Top-up rollouts join the pool, so tau* may be a top-up rollout that beats tau*_mcts (the
  appendix's "higher-reward root-node rollout"); only tau*_mcts is ever written in the no-cache
  branch (SPEC 4). In the cache branch top-up rollouts also go through the buffer comparison, so
  the outcome equals comparing the cache with all of Omega_roll (Algorithm 1's order).
- Batching: the search is batched by actor.search; the cache branch's first rollouts are one
  `engine.sample` call; each top-up round is one call for every short sample; all rescoring is one
  `engine.score` call. The buffer writes of a phase (after the search, after the cache branch's
  rollouts, after each top-up round) are one `buffer.offer_many`, made before the next engine call.
- `build_grpo_groups`: G direct root rollouts in one call, no search, no buffer, no confidence
  selection, no dedup and no top-up (plain GRPO sampling, the paper's ablation, SPEC 6).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Sequence

from actor.engine import Completion, RolloutEngine, SampleRequest, ScoreRequest
from actor.search import (Response, SearchConfig, SearchResult, SearchStats, SearchTask, best_response,
                          make_response, search_many)
from buffer.base import BufferEntry, HighQualityBuffer


@dataclass(frozen=True)
class GroupMember:
    """One training response. `version`: the policy whose log-probs these are (pi_old);
    `generated_version`: the policy that sampled it (older for a cached response)."""

    token_ids: tuple[int, ...]
    text: str
    reward: float
    logprobs: tuple[float, ...]
    source: str  # "mcts_best" | "root" | "cache" | "roll" | "topup"
    version: int
    generated_version: int

    @property
    def confidence(self) -> float:
        return sum(self.logprobs) / len(self.logprobs) if self.logprobs else float("-inf")


@dataclass
class Group:
    """members[0] is tau*; the rest are ordered by confidence (grpo: sampling order)."""

    sample_id: str
    prompt_ids: tuple[int, ...]
    members: list[GroupMember]
    short: bool
    branch: str  # "no_cache" | "cache" | "grpo"
    buffer_event: str  # "stored" | "replaced" | "kept" | "none" | "superseded" (cache branch: a rollout beat the
    # iteration-start entry, but the buffer held a better one by then, so nothing was replaced)
    buffer_written: bool = False  # whether a buffer.offer of this iteration returned True
    topup_rounds: int = 0
    topup_responses: int = 0
    search: SearchStats | None = None
    images: tuple[str, ...] = ()  # the frames the prompt was sampled with (a VLM policy's; else empty)


@dataclass(frozen=True)
class GroupConfig:
    search: SearchConfig  # G, delta_hq and sampling settings come from here
    rollouts: int = 8  # |Omega_roll| sampled first in the cache branch
    topup_rounds: int = 3  # bound on top-up rounds per iteration

    def __post_init__(self):
        if self.rollouts < 1 or self.topup_rounds < 0:
            raise ValueError("rollouts must be >= 1 and topup_rounds >= 0")


def member(response: Response, source: str) -> GroupMember:
    return GroupMember(response.token_ids, response.text, response.reward, response.logprobs,
                       source, response.version, response.version)


def unique(members: Sequence[GroupMember]) -> list[GroupMember]:
    """First occurrence of each exact response text."""
    seen, out = set(), []
    for m in members:
        if m.text not in seen:
            seen.add(m.text)
            out.append(m)
    return out


def compose(pool: Sequence[GroupMember], eligible: Sequence[GroupMember], g: int) -> list[GroupMember]:
    """[tau*] + TopConf_{G-1}(eligible minus tau*), both deduplicated; ties keep pool/eligible order."""
    pool = unique(pool)
    if not pool:
        return []
    star = pool[0]
    for m in pool[1:]:
        if m.reward > star.reward:
            star = m
    rest = [m for m in unique(eligible) if m.text != star.text]
    # stable: earlier first among equal confidence; a non-finite one (a NaN log-prob) ranks last, as
    # a NaN key left the whole order arbitrary (found by review)
    rest = sorted(rest, key=lambda m: -m.confidence if math.isfinite(m.confidence) else math.inf)
    return [star] + rest[: g - 1]


class _State:
    """One sample's candidates in this iteration; `extra` = Omega_root (no cache) / Omega_roll (cache)."""

    branch = ""

    def __init__(self, task: SearchTask, search: SearchStats | None, event: str):
        self.task, self.search = task, search
        self.extra: list[GroupMember] = []
        self.event, self.written = event, False
        self.pending: BufferEntry | None = None  # to offer with the phase's other writes (_offer_pending)
        self.topup_rounds = self.topup_responses = 0

    def pool(self) -> list[GroupMember]:
        raise NotImplementedError

    def add_rollouts(self, responses: Sequence[Response], source: str) -> None:
        self.extra += [member(r, source) for r in responses]

    def offered(self, stored: bool) -> None:
        """The buffer's answer to `pending`."""
        self.written, self.pending = stored or self.written, None

    def shortfall(self, g: int) -> int:
        return g - len(compose(self.pool(), self.extra, g))

    def group(self, g: int) -> Group:
        members = compose(self.pool(), self.extra, g)
        return Group(self.task.sample_id, tuple(self.task.prompt_ids), members, len(members) < g,
                     self.branch, self.event, self.written, self.topup_rounds, self.topup_responses,
                     self.search, tuple(self.task.images))


class _NoCache(_State):
    branch = "no_cache"

    def __init__(self, task: SearchTask, result: SearchResult, config: GroupConfig):
        super().__init__(task, result.stats, "none")
        self.best = None if result.best is None else member(result.best, "mcts_best")
        self.extra = [member(r, "root") for r in result.omega_root]
        if result.best is not None and result.best.reward >= config.search.hq_threshold:
            self.pending = _entry(task.sample_id, result.best)

    def pool(self) -> list[GroupMember]:
        return ([self.best] if self.best else []) + self.extra

    def offered(self, stored: bool) -> None:
        super().offered(stored)
        self.event = "stored" if stored else "none"


class _Cache(_State):
    branch = "cache"

    def __init__(self, task: SearchTask, entry: BufferEntry):
        super().__init__(task, None, "kept")
        self.entry = entry
        self.cached = GroupMember(tuple(entry.token_ids), entry.text, entry.reward, (), "cache",
                                  entry.version, entry.version)
        self.best_offered = entry.reward
        self.superseded = False

    def pool(self) -> list[GroupMember]:
        return ([] if self.superseded else [self.cached]) + self.extra

    def add_rollouts(self, responses: Sequence[Response], source: str) -> None:
        """Append rollouts to Omega_roll and compare the best with the cached response (SPEC 4); a
        better one is offered with the phase's other writes."""
        super().add_rollouts(responses, source)
        best = best_response(responses)
        if best is not None and best.reward > self.best_offered:
            self.superseded, self.event, self.best_offered = True, "replaced", best.reward
            self.pending = _entry(self.task.sample_id, best)

    def offered(self, stored: bool) -> None:
        """The event says what the buffer did: the entry it held at iteration start may have been
        beaten meanwhile (a retried shard's lost attempt wrote a better one), refusing the offer."""
        super().offered(stored)
        if self.superseded:
            self.event = "replaced" if self.written else "superseded"


def _offer_pending(buffer: HighQualityBuffer, states: Sequence[_State]) -> None:
    """The phase's buffer writes in one `offer_many`, before the next engine call.

    A refused offer means an entry at least as good was stored since iteration start, which only a
    retried shard's lost attempt does (samples are disjoint across shards). That attempt, seeded as
    its retry is (services.ray_backend), made this very write: an entry of the same text, tokens,
    reward and version counts as this group's write (it was uncounted, `buffer_writes` one short).
    In a run without retries nothing is refused and the buffer is not read again."""
    pending = [s for s in states if s.pending is not None]
    if not pending:
        return
    stored = buffer.offer_many([s.pending for s in pending])
    refused = [i for i, ok in enumerate(stored) if not ok]
    held = buffer.get_many([pending[i].pending.sample_id for i in refused]) if refused else {}
    for i in refused:
        stored[i] = _same_write(held.get(pending[i].pending.sample_id), pending[i].pending)
    for s, ok in zip(pending, stored, strict=True):
        s.offered(ok)


def _same_write(held: BufferEntry | None, offered: BufferEntry) -> bool:
    """Whether `held` is `offered` but for its time of writing."""
    return held is not None and (held.text, list(held.token_ids), held.reward, held.version) == \
        (offered.text, list(offered.token_ids), offered.reward, offered.version)


def _entry(sample_id: str, r: Response) -> BufferEntry:
    return BufferEntry(sample_id=sample_id, text=r.text, token_ids=list(r.token_ids), reward=r.reward,
                       version=r.version, created_at=time.time())


def _root_rollouts(engine: RolloutEngine, asks: Sequence[tuple[SearchTask, int]],
                   config: SearchConfig) -> list[list[Response]]:
    """One `engine.sample` call: n direct root rollouts per (task, n), scored."""
    requests = [SampleRequest(prefix_ids=tuple(t.prompt_ids), n=n, max_tokens=config.max_tokens,
                              temperature=config.temperature, top_p=config.top_p, images=t.images)
                for t, n in asks]
    outputs: list[list[Completion]] = engine.sample(requests) if requests else []
    return [[make_response((), (), "", c, t.score(c.text)) for c in comps]
            for (t, _), comps in zip(asks, outputs)]


def _top_up(engine: RolloutEngine, buffer: HighQualityBuffer, states: Sequence[_State],
            config: GroupConfig) -> None:
    """Bounded top-up rounds; each is one engine call for every short sample, asking its shortfall."""
    for _ in range(config.topup_rounds):
        short = [(s, s.shortfall(config.search.g)) for s in states]
        short = [(s, n) for s, n in short if n > 0]
        if not short:
            return
        outputs = _root_rollouts(engine, [(s.task, n) for s, n in short], config.search)
        for (s, _), responses in zip(short, outputs):
            s.add_rollouts(responses, "topup")
            s.topup_rounds += 1
            s.topup_responses += len(responses)
        _offer_pending(buffer, states)


def _rescore_cached(engine: RolloutEngine, states: Sequence[_State]) -> None:
    """Teacher-force every retained cached response under pi_old in one `engine.score` call."""
    kept = [s for s in states if isinstance(s, _Cache) and not s.superseded]
    if not kept:
        return
    scores = engine.score([ScoreRequest(prefix_ids=tuple(s.task.prompt_ids),
                                        continuation_ids=tuple(s.entry.token_ids), images=s.task.images)
                           for s in kept])
    for s, logprobs in zip(kept, scores):
        s.cached = replace(s.cached, logprobs=tuple(float(x) for x in logprobs), version=engine.version)


def build_groups(engine: RolloutEngine, buffer: HighQualityBuffer, tasks: Sequence[SearchTask],
                 cached: Sequence[BufferEntry | None], config: GroupConfig) -> list[Group]:
    """One QS-GRPO group per task, in task order; `cached[i]` = B(xi_i) at iteration start or None."""
    if len(tasks) != len(cached):
        raise ValueError("tasks and cached entries must align")
    for t, e in zip(tasks, cached):
        if e is not None and e.sample_id != t.sample_id:
            raise ValueError(f"cached entry of {e.sample_id!r} given for sample {t.sample_id!r}")
    fresh = [t for t, e in zip(tasks, cached) if e is None]
    results = iter(search_many(engine, fresh, config.search) if fresh else [])
    states = [_NoCache(t, next(results), config) if e is None else _Cache(t, e)
              for t, e in zip(tasks, cached)]
    _offer_pending(buffer, states)
    cache_states = [s for s in states if isinstance(s, _Cache)]
    rolls = _root_rollouts(engine, [(s.task, config.rollouts) for s in cache_states], config.search)
    for s, responses in zip(cache_states, rolls):
        s.add_rollouts(responses, "roll")
    _offer_pending(buffer, states)
    _top_up(engine, buffer, states, config)
    _rescore_cached(engine, states)
    return [s.group(config.search.g) for s in states]


def build_grpo_groups(engine: RolloutEngine, tasks: Sequence[SearchTask], config: SearchConfig) -> list[Group]:
    """Baseline `grpo`: G direct root rollouts per task in one call; nothing else (module docstring)."""
    outputs = _root_rollouts(engine, [(t, config.g) for t in tasks], config)
    return [Group(t.sample_id, tuple(t.prompt_ids), [member(r, "roll") for r in responses],
                  len(responses) < config.g, "grpo", "none", images=tuple(t.images))
            for t, responses in zip(tasks, outputs)]
