"""Redis-backed high-quality buffer (SPEC 4): durable, shared by every actor of a job.

Layout: one Redis hash per job namespace, key `qsgrpo:hq:<namespace>`, field = sample_id,
value = the entry's JSON (`BufferEntry.to_json`; never pickle). One hash per job keeps
`len`/`clear`/`items` to single commands (HLEN, DEL, HSCAN) and isolates jobs by key.

`offer` is one Lua script, so the threshold test, the read of the stored reward and the write
happen atomically inside Redis whatever the number of concurrent writers. The reward is passed
as `repr(float)` and the stored one read back from the JSON; both are parsed by strtod, so the
comparison is exact on doubles (equal rewards never replace).

Connection errors and timeouts (including a Redis that is restarting or still loading its AOF) are
retried with bounded exponential backoff; redis-py reconnects on the next attempt, so a server
restarted within the retries' backoffs is picked up transparently (the defaults wait about 7 s in
all; a job's buffer waits `buffer.outage_s` through `retries_for`). redis-py's own retry is
switched off so that this one bounded policy is the only one. An `offer` whose reply was lost to a
connection error may have been applied: each call carries a fresh token, and the script that stores
an entry also marks its token (`qsgrpo:hq-offer:<digest of the namespace>:<token>`, expiring after
`OFFER_TOKEN_TTL_S`), so a retry of an applied call answers True even if a higher reward has
replaced the entry since. The tokens have their own key family and a fixed-length digest of the
namespace, so that one namespace's tokens are exactly the keys that start with its
`offer_token_prefix`. (They were `<key>:offer:<token>`, which namespaces with a colon broke: the
hash of the namespace `team:offer:x` started with the token prefix of `team`, and deleting that
job's tokens deleted the other job's buffer; found by review.)
Durability across Redis restarts comes from the server's AOF (deployment: `appendonly yes`).
"""
from __future__ import annotations

import hashlib
import time
import uuid
from typing import Callable, Iterable, TypeVar

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from buffer.base import BufferEntry, HighQualityBuffer

KEY_PREFIX = "qsgrpo:hq"
T = TypeVar("T")


def namespace_key(namespace: str) -> str:
    """The Redis hash of buffer namespace `namespace`."""
    return f"{KEY_PREFIX}:{namespace}"


def offer_token_prefix(namespace: str) -> str:
    """What every offer token key of namespace `namespace` starts with, and no other key of this
    module (the module docstring)."""
    digest = hashlib.sha256(namespace.encode()).hexdigest()[:32]
    return f"{KEY_PREFIX}-offer:{digest}:"


RETRIABLE = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, TimeoutError)


def call_with_backoff(op: Callable[[int], T], retries: int, backoff_s: float, max_backoff_s: float) -> T:
    """Run `op(attempt)`, retrying connection errors/timeouts with bounded exponential backoff.

    Shared by every Redis client of the project (this buffer, services.registry)."""
    delay = backoff_s
    for attempt in range(retries + 1):
        try:
            return op(attempt)
        except RETRIABLE:
            if attempt == retries:
                raise
            time.sleep(delay)
            delay = min(2 * delay, max_backoff_s)
    raise AssertionError("unreachable")

def retries_for(outage_s: float, backoff_s: float = 0.05, max_backoff_s: float = 2.0) -> int:
    """The fewest retries whose backoffs (`call_with_backoff`'s) add up to at least `outage_s`: a
    client that gives up no sooner than that after a server stops answering."""
    if outage_s > 0 and not 0 < backoff_s <= max_backoff_s:
        raise ValueError("need 0 < backoff_s <= max_backoff_s to last an outage")
    retries, waited, delay = 0, 0.0, backoff_s
    while waited < outage_s:
        waited, delay, retries = waited + delay, min(2 * delay, max_backoff_s), retries + 1
    return retries


# An offer's token outlives every retry of it: (retries + 1) socket timeouts plus the backoffs
# (`buffer.outage_s` is at most 600 s).
OFFER_TOKEN_TTL_S = 3600

# KEYS[1] = namespace hash, KEYS[2] = this call's token key; ARGV = sample_id, reward, threshold,
# entry JSON, token TTL in seconds. Returns 1 iff this call stored the entry, now or on an earlier
# attempt whose reply was lost.
_OFFER_LUA = """
if redis.call('EXISTS', KEYS[2]) == 1 then
  return 1
end
local reward = tonumber(ARGV[2])
local threshold = tonumber(ARGV[3])
if reward == nil or reward ~= reward or threshold == nil or reward < threshold then
  return 0
end
local current = redis.call('HGET', KEYS[1], ARGV[1])
if current then
  local stored = tonumber(cjson.decode(current)['reward'])
  if stored == nil then
    return redis.error_reply('stored entry without a numeric reward: ' .. ARGV[1])
  end
  if stored >= reward then
    return 0
  end
end
redis.call('HSET', KEYS[1], ARGV[1], ARGV[4])
redis.call('SET', KEYS[2], '1', 'EX', tonumber(ARGV[5]))
return 1
"""


def _text(value: str | bytes) -> str:
    return value.decode() if isinstance(value, bytes) else value


class RedisBuffer(HighQualityBuffer):
    """`HighQualityBuffer` on a Redis hash; see the module docstring for layout and retries."""

    def __init__(
        self,
        client: redis.Redis,
        namespace: str,
        threshold: float,
        retries: int = 8,
        backoff_s: float = 0.05,
        max_backoff_s: float = 2.0,
    ):
        super().__init__(namespace, threshold)
        if retries < 0 or backoff_s < 0 or max_backoff_s < backoff_s:
            raise ValueError("need retries >= 0 and 0 <= backoff_s <= max_backoff_s")
        self._client = client
        self._key = namespace_key(namespace)
        self._retries = retries
        self._backoff_s = backoff_s
        self._max_backoff_s = max_backoff_s
        self._offer_script = client.register_script(_OFFER_LUA)

    @classmethod
    def from_url(
        cls,
        url: str,
        namespace: str,
        threshold: float,
        socket_timeout_s: float = 5.0,
        **retry_options,
    ) -> "RedisBuffer":
        """Connect lazily to `url` (redis://host:port/db); `retry_options` go to __init__."""
        client = redis.Redis.from_url(
            url,
            socket_timeout=socket_timeout_s,
            socket_connect_timeout=socket_timeout_s,
            retry=Retry(NoBackoff(), 0),
        )
        return cls(client, namespace, threshold, **retry_options)

    @property
    def key(self) -> str:
        """The Redis hash holding this namespace."""
        return self._key

    def close(self) -> None:
        self._client.close()

    def _call(self, op: Callable[[int], T]) -> T:
        return call_with_backoff(op, self._retries, self._backoff_s, self._max_backoff_s)

    def get(self, sample_id: str) -> BufferEntry | None:
        raw = self._call(lambda _: self._client.hget(self._key, sample_id))
        return None if raw is None else BufferEntry.from_json(raw)

    def get_many(self, sample_ids: Iterable[str]) -> dict[str, BufferEntry]:
        ids = list(sample_ids)
        if not ids:
            return {}
        raws = self._call(lambda _: self._client.hmget(self._key, ids))
        return {i: BufferEntry.from_json(raw) for i, raw in zip(ids, raws) if raw is not None}

    def offer(self, entry: BufferEntry) -> bool:
        if not self.accepts(entry.reward):
            return False
        entry.validate()
        keys = [self._key, f"{offer_token_prefix(self.namespace)}{uuid.uuid4().hex}"]
        args = [entry.sample_id, repr(float(entry.reward)), repr(self.threshold), entry.to_json(),
                OFFER_TOKEN_TTL_S]
        return self._call(lambda _: bool(self._offer_script(keys=keys, args=args)))

    def items(self) -> list[tuple[str, BufferEntry]]:
        raws = self._call(lambda _: dict(self._client.hscan_iter(self._key, count=500)))
        pairs = [(_text(k), BufferEntry.from_json(v)) for k, v in raws.items()]
        return sorted(pairs, key=lambda pair: pair[0])

    def __len__(self) -> int:
        return int(self._call(lambda _: self._client.hlen(self._key)))

    def clear(self) -> None:
        self._call(lambda _: self._client.delete(self._key))
