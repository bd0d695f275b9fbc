"""The high-quality response buffer B(xi) of SPEC 4: the interface every implementation obeys.

A buffer holds at most one response per sample for one job (its namespace). `offer` is an atomic
compare-and-set: it stores the entry iff its reward is >= the buffer's threshold delta_hq AND the
sample has no entry yet or the new reward is strictly higher than the stored one. An equal reward
never replaces (the first writer keeps the slot). The buffer knows nothing about search, groups or
policies; deciding which branch a sample takes is the caller's job (SPEC 4).

Entries are stored as JSON text, never pickle, so any process (or a person with redis-cli) can read
them and no stored value can run code. Readers always get fresh copies.

Implementations: `buffer.memory.MemoryBuffer` (in-process, thread-safe) and
`buffer.redis_buffer.RedisBuffer` (Redis, durable, safe across processes). This module and
`buffer.memory` must not import redis.
"""
from __future__ import annotations

import abc
import json
import math
from dataclasses import asdict, dataclass
from typing import Iterable, Sequence


@dataclass
class BufferEntry:
    """One cached response. `created_at` is Unix time in seconds; `version` the policy version."""

    sample_id: str
    text: str
    token_ids: list[int]
    reward: float
    version: int
    created_at: float = 0.0

    def to_json(self) -> str:
        """Compact, strict JSON (no NaN/inf): the only stored form."""
        return json.dumps(asdict(self), separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_json(cls, text: str | bytes) -> "BufferEntry":
        """Parse and type-check a stored value; raises ValueError, naming the field, on anything
        malformed (not JSON, a missing or extra field, a value of another type: nothing is coerced,
        so a stored "2.1" is not a reward and 1.7 is not a token id)."""
        data = json.loads(text)  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        if not isinstance(data, dict) or set(data) != set(cls.__dataclass_fields__):
            raise ValueError(f"not a BufferEntry: {text!r:.200}")
        _check_types(data)
        entry = cls(**{**data, "reward": float(data["reward"]), "created_at": float(data["created_at"])})
        entry.validate()
        return entry

    def validate(self) -> None:
        """Raise ValueError unless the entry can be stored and read back by `from_json`: every field
        of its type, a non-empty id, a finite reward, int token ids, text that is valid Unicode.
        (Before, a float version was stored, and then every read of its namespace raised; and a text
        with a lone surrogate was stored, and then every offer for its sample failed in Redis's Lua,
        whose JSON decoder refuses the escape, found by review.)"""
        _check_types({name: getattr(self, name) for name in self.__dataclass_fields__})
        if not self.sample_id:
            raise ValueError("sample_id must be a non-empty string")
        if not math.isfinite(self.reward):
            raise ValueError(f"reward must be finite, got {self.reward!r}")
        if not all(isinstance(t, int) and not isinstance(t, bool) for t in self.token_ids):
            raise ValueError("token_ids must be ints")
        for name in ("sample_id", "text"):
            try:
                getattr(self, name).encode("utf-8")
            except UnicodeEncodeError:  # a lone surrogate, which JSON writes as an escape Redis's cjson refuses
                raise ValueError(f"BufferEntry {self.sample_id!r:.80}: {name} is not valid Unicode (a lone "
                                 "surrogate)") from None


_FIELD_TYPES = (("sample_id", str, "str"), ("text", str, "str"), ("token_ids", (list, tuple), "a list"),
                ("reward", (int, float), "a number"), ("version", int, "int"), ("created_at", (int, float), "a number"))


def _check_types(values: dict) -> None:
    """ValueError naming the first field of `values` (a BufferEntry's) whose value is not of its
    type; a bool is no number here."""
    for name, kind, described in _FIELD_TYPES:
        value = values[name]
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ValueError(f"BufferEntry {values['sample_id']!r:.80}: {name} is {value!r:.80}, not {described}")


def check_namespace(namespace: str) -> str:
    """A job namespace: non-empty printable text without whitespace."""
    if not isinstance(namespace, str) or not namespace or any(c.isspace() for c in namespace):
        raise ValueError(f"namespace must be non-empty text without whitespace, got {namespace!r}")
    return namespace


class HighQualityBuffer(abc.ABC):
    """At most one response per sample for one job namespace; see the module docstring."""

    def __init__(self, namespace: str, threshold: float):
        self._namespace = check_namespace(namespace)
        if not math.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold!r}")
        self._threshold = float(threshold)

    @property
    def namespace(self) -> str:
        return self._namespace

    @property
    def threshold(self) -> float:
        """delta_hq: the minimum reward an entry needs to be stored."""
        return self._threshold

    def accepts(self, reward: float) -> bool:
        """Whether a reward clears the threshold (the stored-reward comparison is `offer`'s job)."""
        return math.isfinite(reward) and reward >= self._threshold

    @abc.abstractmethod
    def get(self, sample_id: str) -> BufferEntry | None:
        """The stored entry of a sample, or None."""

    @abc.abstractmethod
    def get_many(self, sample_ids: Iterable[str]) -> dict[str, BufferEntry]:
        """Stored entries of the given samples, keyed by id; samples without one are absent."""

    @abc.abstractmethod
    def offer(self, entry: BufferEntry) -> bool:
        """Atomic compare-and-set; True iff the entry was stored (see the module docstring).

        An entry with a non-finite reward is rejected (False), never stored, as is any entry whose
        reward is under the threshold; a malformed one that clears it (empty sample_id, non-int
        token ids) raises ValueError.
        """

    def offer_many(self, entries: Sequence[BufferEntry]) -> list[bool]:
        """`offer` of each entry, in order (each one its own compare-and-set); the results in order.
        A buffer behind a round trip (the Ray actor's) makes it one call."""
        return [self.offer(e) for e in entries]

    @abc.abstractmethod
    def items(self) -> list[tuple[str, BufferEntry]]:
        """All (sample_id, entry) pairs of this namespace, sorted by sample_id."""

    @abc.abstractmethod
    def __len__(self) -> int:
        """Number of samples with an entry in this namespace."""

    @abc.abstractmethod
    def clear(self) -> None:
        """Remove every entry of this namespace (other namespaces are untouched)."""
