"""The rollout engine interface: what the search, the group builder and the actors ask of a policy.

An engine samples complete continuations of token prefixes under the policy version it holds,
scores given continuations by teacher forcing, and loads new weights with a version number.
It knows nothing about rewards, trees or buffers. All log-probabilities it returns are the raw,
temperature-1 token log-probabilities of SPEC 0, whatever temperature/top-p sampling used.

Every call is batched: one call carries many prefixes (many samples' search nodes at once), so
the implementation can schedule them together and share their prefix cache.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Protocol, Sequence


@dataclass(frozen=True)
class SampleRequest:
    """Sample `n` continuations of `prefix_ids` (prompt + any partial response)."""

    prefix_ids: tuple[int, ...]
    n: int = 1
    max_tokens: int = 256
    temperature: float = 1.0
    top_p: float = 1.0
    stop: tuple[str, ...] = ()
    seed: int | None = None
    images: tuple[str, ...] = ()  # frame paths, passed as multi-modal data to a VLM policy


@dataclass
class Completion:
    """One sampled continuation. `logprobs[i]` is the raw log-prob of `token_ids[i]`."""

    token_ids: list[int]
    text: str
    logprobs: list[float]
    finish_reason: str  # "stop" (EOS or a stop string) or "length"
    cached_tokens: int = 0  # prefix tokens of this request served from the prefix cache
    version: int = 0  # policy version that produced it
    prompt_tokens: int | None = None  # the prompt's length as the engine ran it (a VLM's frames expanded); None: the ids'


@dataclass(frozen=True)
class ScoreRequest:
    """Teacher-force `continuation_ids` after `prefix_ids`; images as in SampleRequest."""

    prefix_ids: tuple[int, ...]
    continuation_ids: tuple[int, ...]
    images: tuple[str, ...] = ()


@dataclass
class EngineStats:
    """Counters since the engine started (for benchmarks and metrics)."""

    prompt_tokens: int = 0
    cached_prompt_tokens: int = 0
    generated_tokens: int = 0
    requests: int = 0
    extra: dict = field(default_factory=dict)


class RolloutEngine(Protocol):
    """Implemented by `actor.vllm_engine.VLLMEngine` (and by scripted fakes in tests)."""

    @property
    def version(self) -> int: ...

    def sample(self, requests: Sequence[SampleRequest]) -> list[list[Completion]]:
        """One list of `request.n` completions per request, in request order."""
        ...

    def score(self, requests: Sequence[ScoreRequest]) -> list[list[float]]:
        """Per request, the raw log-prob of every continuation token under the current weights."""
        ...

    def load_weights(self, state_dict: Mapping[str, "object"], version: int) -> None:
        """Replace the weights (a name -> tensor mapping) and set the version; resets any cache."""
        ...

    def stats(self) -> EngineStats: ...
