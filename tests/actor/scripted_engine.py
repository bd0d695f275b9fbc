"""A scripted fake of the rollout ENGINE (actor.engine.RolloutEngine), not of the search.

Tests script, per exact prefix (a tuple of token ids), the queue of completions the engine will
return; every `sample` request of n takes the next n from that prefix's queue (an unscripted prefix
or an exhausted queue is a test error). Every call is recorded. `score` teacher-forces with a
given function of (prefix, continuation). A prefix-cache model reports, per completion, the
longest prefix of its request that an earlier call already processed (prompt + generated tokens).

Token scheme (no tokenizer): small fixed ids for the format tags and a newline, ids >= 10 are words "x<id> ".
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Callable, Sequence

from actor.engine import Completion, EngineStats, SampleRequest, ScoreRequest

OPEN, CLOSE, META_OPEN, META_CLOSE, ANS_OPEN, ANS_CLOSE, EOS, NEWLINE = 1, 2, 3, 4, 5, 6, 7, 8
TAGS = {OPEN: "<think_step>", CLOSE: "</think_step>", META_OPEN: "<meta_action>",
        META_CLOSE: "</meta_action>", ANS_OPEN: "<answer>", ANS_CLOSE: "</answer>", EOS: "", NEWLINE: "\n"}


def decode(ids: Sequence[int]) -> str:
    return "".join(TAGS.get(i, f"x{i} ") for i in ids)


def unit(*words: int) -> list[int]:
    """One reasoning unit: <think_step> words </think_step>."""
    return [OPEN, *words, CLOSE]


def terminal(meta: int) -> list[int]:
    """Meta-action and answer holding the word `meta` (rewards key on it), then EOS."""
    return [META_OPEN, meta, META_CLOSE, ANS_OPEN, meta, ANS_CLOSE, EOS]


@dataclass(frozen=True)
class Scripted:
    """One scripted completion: tokens and their log-probs (default -0.5 each)."""

    token_ids: tuple[int, ...]
    logprobs: tuple[float, ...] | None = None
    finish_reason: str = "stop"

    def completion(self, cached: int, version: int) -> Completion:
        lps = self.logprobs if self.logprobs is not None else (-0.5,) * len(self.token_ids)
        assert len(lps) == len(self.token_ids), "scripted logprobs must match tokens"
        return Completion(token_ids=list(self.token_ids), text=decode(self.token_ids), logprobs=list(lps),
                          finish_reason=self.finish_reason, cached_tokens=cached, version=version)


def s(*parts: Sequence[int], lp: float | Sequence[float] = -0.5, finish: str = "stop") -> Scripted:
    """Scripted completion from token parts; `lp` one log-prob for all tokens or one per token;
    `finish` its finish reason ("length": the engine cut it)."""
    ids = tuple(t for p in parts for t in p)
    lps = (float(lp),) * len(ids) if isinstance(lp, (int, float)) else tuple(lp)
    return Scripted(ids, lps, finish)


def reward_by_meta(table: dict[int, float], default: float = 0.0) -> Callable[[str], float]:
    """score(text): the reward of the meta-action word, `default` when missing or malformed."""
    def score(text: str) -> float:
        start, end = text.find(TAGS[META_OPEN]), text.find(TAGS[META_CLOSE])
        if start < 0 or end < 0:
            return default
        word = text[start + len(TAGS[META_OPEN]): end].strip()
        return table.get(int(word[1:]), default) if word.startswith("x") else default
    return score


def default_scorer(prefix: tuple[int, ...], continuation: tuple[int, ...]) -> list[float]:
    """A deterministic teacher-forcing rule different from any scripted sampling log-prob."""
    return [-0.01 * (1 + (t + i) % 9) for i, t in enumerate(continuation)]


class ScriptedEngine:
    """RolloutEngine implementation that replays a script (module docstring)."""

    def __init__(self, script: dict[tuple[int, ...], Sequence[Scripted]],
                 scorer: Callable[[tuple[int, ...], tuple[int, ...]], list[float]] = default_scorer,
                 version: int = 0):
        self._queues = {tuple(k): list(v) for k, v in script.items()}
        self._cursor: dict[tuple[int, ...], int] = defaultdict(int)
        self._scorer = scorer
        self._version = version
        self._seen: list[tuple[int, ...]] = []
        self.sample_calls: list[list[SampleRequest]] = []
        self.score_calls: list[list[ScoreRequest]] = []
        self._stats = EngineStats()

    @property
    def version(self) -> int:
        return self._version

    def remaining(self, prefix: Sequence[int]) -> int:
        prefix = tuple(prefix)
        return len(self._queues.get(prefix, ())) - self._cursor[prefix]

    def _cached(self, prefix: tuple[int, ...]) -> int:
        best = 0
        for seq in self._seen:
            n = 0
            while n < min(len(seq), len(prefix)) and seq[n] == prefix[n]:
                n += 1
            best = max(best, n)
        return best

    def sample(self, requests: Sequence[SampleRequest]) -> list[list[Completion]]:
        self.sample_calls.append(list(requests))
        out, processed = [], []
        for req in requests:
            prefix = tuple(req.prefix_ids)
            if prefix not in self._queues:
                raise KeyError(f"unscripted prefix {prefix}")
            start = self._cursor[prefix]
            items = self._queues[prefix][start: start + req.n]
            if len(items) < req.n:
                raise IndexError(f"script for {prefix} exhausted: wanted {req.n}, have {len(items)}")
            self._cursor[prefix] = start + req.n
            cached = self._cached(prefix)
            comps = [it.completion(cached, self._version) for it in items]
            processed += [prefix + tuple(c.token_ids) for c in comps]
            self._stats.prompt_tokens += len(prefix) * req.n
            self._stats.cached_prompt_tokens += cached * req.n
            self._stats.generated_tokens += sum(len(c.token_ids) for c in comps)
            out.append(comps)
        self._stats.requests += len(requests)
        self._seen += processed
        return out

    def score(self, requests: Sequence[ScoreRequest]) -> list[list[float]]:
        self.score_calls.append(list(requests))
        return [list(self._scorer(tuple(r.prefix_ids), tuple(r.continuation_ids))) for r in requests]

    def load_weights(self, state_dict, version: int) -> None:
        self._version = version
        self._seen.clear()

    def stats(self) -> EngineStats:
        return self._stats
