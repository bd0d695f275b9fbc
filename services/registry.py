"""The job registry: every job's state, progress and per-iteration metrics, in Redis.

Everything the API reports lives here, not in the API process, so an API restart loses nothing;
durability across Redis restarts comes from the server's AOF. Values are JSON, never pickle.

Layout (`P` = the configured prefix, default `qsgrpo`):
- `P:job:<id>`          hash, one JSON value per `JobRecord` field, plus `_op` (see below) and
                        `_claims`, the out_dir and build directory it claimed;
- `P:job:<id>:metrics`  hash, field = iteration step, value = that iteration's metrics JSON, so a
                        resumed job that replays a step overwrites it instead of duplicating it;
- `P:job:<id>:deleted`  the operation id of the `delete` that removed the job, for an hour (a retry
                        after a lost reply knows its own delete);
- `P:jobs`              sorted set of job ids scored by creation time (the listing order);
- `P:out_dirs`          hash, field = a job's out_dir (absolute), value = the id of the job that
                        writes it: a new job's start clears its out_dir's checkpoints, so no two
                        jobs may share one, nor may one lie inside another's (a job in `D` would
                        clear `D/checkpoints`, another job's out_dir or not; `create` claims it in
                        the same script that stores the job, so of two submissions at once only one
                        gets it);
- `P:out_dirs:index`    sorted set of the claimed out_dirs (all score 0), for the lexical range
                        that finds one inside a new out_dir without reading every claim;
- `P:builds`            hash, field = a toy policy build directory (`<cache_dir>/<preset>`, absolute)
                        a job builds into, value = the first such job (once that job is deleted,
                        the earliest other; freed with the last): a build replaces that
                        directory whole, and a job clears its out_dir's checkpoints, so no out_dir
                        and build directory may meet (be one, or one inside the other; a build's
                        lock file and temporary directory beside it count as its), nor two build
                        directories nest (found by review: a job writing in a build made it
                        unusable to every job on it, or was deleted by it);
- `P:builds:index`      its lexical index, as `P:out_dirs:index`; `P:builds:filled` marks that the
                        jobs registered before build claims existed have had theirs claimed.

State changes go through `transition`: one Lua script that applies the change only if the job is
in one of the expected states (compare-and-set), so an API cancel and a driver start cannot both
win. Each call carries a fresh operation id stored with the change, so a retry after a reply lost
to a dropped connection recognises its own write instead of reporting a conflict.

Every other write to an existing job (`update`, `record_iteration`, `drop_steps_after`) is one
script too (`_WRITE_LUA`) that writes only if the job's hash exists, so a job removed meanwhile is
never re-created as a partial hash that no read decodes, however the calls interleave. `delete`
removes a job (in the states its caller allows) with its series, its listing entry, its out_dir
claim, its build claim (which passes to another job on that build) and the keys its caller names,
in one script too.

Connection errors and timeouts are retried with bounded exponential backoff (redis-py's own retry
is switched off so this is the only policy); every write but `transition` and `delete` is an
idempotent overwrite, and those two know their own write by its operation id.
The registry knows nothing about Ray, HTTP or training.
"""
from __future__ import annotations

import json
import logging
import re
import time
import uuid
from typing import Any, Callable, Iterable, Literal, TypeVar

import redis
from pydantic import BaseModel, Field
from redis.backoff import NoBackoff
from redis.retry import Retry

from buffer.redis_buffer import call_with_backoff  # one retry policy for every Redis client
from qsgrpo.jsondata import jsonable

log = logging.getLogger(__name__)

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
ACTIVE_STATES: frozenset[str] = frozenset({"queued", "running"})
TERMINAL_STATES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})
MAX_ERROR_CHARS = 8000
T = TypeVar("T")

# KEYS[1] = job hash; ARGV = op id ("" for a write that marks none), n, n allowed states (JSON),
# then field/value pairs. Returns 1 if applied (or already applied by this op id), 0 on a state
# mismatch, -1 if missing.
_TRANSITION_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
if ARGV[1] ~= '' and redis.call('HGET', KEYS[1], '_op') == ARGV[1] then return 1 end
local state = redis.call('HGET', KEYS[1], 'state')
local n = tonumber(ARGV[2])
local allowed = false
for i = 3, 2 + n do
  if ARGV[i] == state then allowed = true end
end
if not allowed then return 0 end
local first = 4 + n
local w = tonumber(ARGV[3 + n])
for i = first, first + 2 * w - 1, 2 do
  if redis.call('HGET', KEYS[1], ARGV[i]) ~= ARGV[i + 1] then return 0 end
end
if ARGV[1] ~= '' then redis.call('HSET', KEYS[1], '_op', ARGV[1]) end
for i = first + 2 * w, #ARGV, 2 do
  redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1])
end
return 1
"""


# KEYS[1] = job hash, KEYS[2] = its metrics series; ARGV = a step after which the series' steps are
# removed ("" removes none), a step and its entry's JSON to store in the series ("" and "" for none),
# a step whose series entry (after those writes) becomes the job's `metrics` ("" for none; "{}" where
# the series has no such step), then field/value pairs for KEYS[1].
# Returns 1 once written, -1 (and nothing written) if the job's hash does not exist.
_WRITE_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
if ARGV[1] ~= '' then
  local after = tonumber(ARGV[1])
  for _, step in ipairs(redis.call('HKEYS', KEYS[2])) do
    if tonumber(step) > after then redis.call('HDEL', KEYS[2], step) end
  end
end
if ARGV[2] ~= '' then redis.call('HSET', KEYS[2], ARGV[2], ARGV[3]) end
if ARGV[4] ~= '' then
  redis.call('HSET', KEYS[1], 'metrics', redis.call('HGET', KEYS[2], ARGV[4]) or '{}')
end
for i = 5, #ARGV, 2 do
  redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1])
end
return 1
"""


# What the job hash `job` claimed: its out_dir and its toy build directory, or nil for none. A job
# registered since they were recorded holds them in `_claims` (JSON [out_dir, build dir], "" for
# none; `_CREATE_LUA`); one from before has them from its config: its `out_dir`, and
# `<policy.cache_dir>/<policy.preset>` where it builds the toy policy (no `model_path`), as
# `PolicyConfig.build_dir` does (a stored config's paths are resolved).
_CLAIMED_LUA = """
local function claimed(job)
  local ok, dirs = pcall(cjson.decode, redis.call('HGET', job, '_claims') or 'null')
  if ok and type(dirs) == 'table' then
    return dirs[1] ~= '' and dirs[1] or nil, dirs[2] ~= '' and dirs[2] or nil
  end
  local parsed, config = pcall(cjson.decode, redis.call('HGET', job, 'config') or 'null')
  if not parsed or type(config) ~= 'table' then return nil, nil end
  local out, build, policy = config['out_dir'], nil, config['policy']
  if type(policy) == 'table' and (policy['model_path'] == nil or policy['model_path'] == cjson.null)
      and type(policy['cache_dir']) == 'string' and type(policy['preset']) == 'string' then
    build = policy['cache_dir'] .. '/' .. policy['preset']
  end
  return type(out) == 'string' and out or nil, build
end
"""

# KEYS[1] = job hash, KEYS[2] = its metrics series, KEYS[3] = the job index, KEYS[4] = out_dir claims,
# KEYS[5] = their lexical index, KEYS[6] = the job's deletion mark, KEYS[7] = toy-build claims,
# KEYS[8] = their lexical index, then further keys that go with the job (its buffer's hash); ARGV = op
# id, the mark's lifetime in seconds, job id, then the states (JSON) the job may be in. The claims
# freed are the job's own (`claimed`): its out_dir's, and its build directory's unless another job
# builds there, which then holds it (the earliest registered). Returns 1 once removed (also when this
# op removed it on a try whose reply was lost: the mark holds the op id), 0 (and nothing removed) if
# the job is in none of those states, -1 if it is missing.
_DELETE_LUA = _CLAIMED_LUA + """
local id = ARGV[3]
if redis.call('GET', KEYS[6]) == ARGV[1] then return 1 end
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
local state = redis.call('HGET', KEYS[1], 'state')
local allowed = false
for i = 4, #ARGV do
  if ARGV[i] == state then allowed = true end
end
if not allowed then return 0 end
local out, build = claimed(KEYS[1])
if out and redis.call('HGET', KEYS[4], out) == id then
  redis.call('HDEL', KEYS[4], out)
  redis.call('ZREM', KEYS[5], out)
end
if build and redis.call('HGET', KEYS[7], build) == id then
  local prefix, heir = string.match(KEYS[1], '^(.*):job:[^:]*$'), nil
  for _, job in ipairs(redis.call('ZRANGE', KEYS[3], 0, -1)) do
    if job ~= id and select(2, claimed(prefix .. ':job:' .. job)) == build then
      heir = job
      break
    end
  end
  if heir then
    redis.call('HSET', KEYS[7], build, heir)
  else
    redis.call('HDEL', KEYS[7], build)
    redis.call('ZREM', KEYS[8], build)
  end
end
redis.call('ZREM', KEYS[3], id)
redis.call('DEL', KEYS[1], KEYS[2])
for i = 9, #KEYS do redis.call('DEL', KEYS[i]) end
redis.call('SET', KEYS[6], ARGV[1], 'EX', ARGV[2])
return 1
"""
DELETE_MARK_TTL_S = 3600  # outlives every retry of a delete, as the buffer's offer tokens do


class JobRecord(BaseModel):
    """One job as stored; `config` is the validated job config with its paths resolved."""

    id: str
    name: str
    state: JobState
    config: dict[str, Any]
    iterations: int
    step: int = 0
    metrics: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None
    summary: dict[str, Any] | None = None
    submission_id: str | None = None
    attempts: int = 0
    cancel_requested: bool = False
    resume: bool = False
    driver_pid: int | None = None
    created_at: float
    updated_at: float
    started_at: float | None = None
    finished_at: float | None = None


class JobNotFound(KeyError):
    """No job with this id in the registry."""

    def __str__(self) -> str:
        return f"no job {self.args[0]!r}"


def _text(value: str | bytes) -> str:
    return value.decode() if isinstance(value, bytes) else value


def _encode(fields: dict[str, Any]) -> dict[str, str]:
    return {name: json.dumps(value, allow_nan=False) for name, value in fields.items()}


def new_job_id() -> str:
    return uuid.uuid4().hex[:12]

# KEYS[1] = job hash, KEYS[2] = job index, KEYS[3] = out_dir claims, KEYS[4] = their lexical index,
# KEYS[5] = toy-build claims, KEYS[6] = their lexical index, KEYS[7] = the mark that KEYS[5] holds
# the builds of the jobs registered before it existed; ARGV = job id, creation time, out_dir and
# build dir ("" for none; absolute, resolved), then field/value pairs.
# Returns "" once stored (also when this job already holds the claims: a retry), else {the id of
# the job whose claim is in the way, its directory, the kind} (`OutDirTaken.KINDS`):
# - "out_dir": another job's out_dir is the new out_dir, one it lies inside (one lookup per parent),
#   or one inside it (a range of the index: every member between "D/" and "D0" starts with "D/",
#   '0' being the byte after '/');
# - "in_build" / "holds_build": the new out_dir is or lies inside a claimed build directory (or its
#   build's lock file or temporary directory beside it, policy/build.py), or holds one;
# - "build_meets_out_dir": the new build directory is, holds or lies inside another job's out_dir;
# - "build_in_build": it lies inside, or holds, another build directory (one may be shared, not nested).
# A member whose claim was freed with HDEL is dropped from its index when met; an index missing
# beside claims (made before it) is rebuilt. A build claim keeps the first job that named it (until
# `_DELETE_LUA` removes that job); the builds of jobs registered before build claims existed are
# claimed once, from their configs. The job's hash records what it claimed (`_claims`).
_CREATE_LUA = _CLAIMED_LUA + """
local id, new, build = ARGV[1], ARGV[3], ARGV[4]
local function parent(path) return string.match(path, '^(.*)/[^/]*$') or '' end
local function after(text)  -- the least string greater than every string that starts with `text`
  return string.sub(text, 1, -2) .. string.char(string.byte(text, -1) + 1)
end
local function held_from(hash, index, prefix)  -- a claim (not this job's) starting with `prefix`
  local low = '[' .. prefix
  while true do
    local found = redis.call('ZRANGEBYLEX', index, low, '(' .. after(prefix), 'LIMIT', 0, 1)
    if #found == 0 then return nil end
    local owner = redis.call('HGET', hash, found[1])
    if not owner then
      redis.call('ZREM', index, found[1])
    elseif owner ~= id then
      return {owner, found[1]}
    end
    low = '(' .. found[1]
  end
end
local function held_inside(hash, index, dir) return held_from(hash, index, dir .. '/') end
-- a claim at a build's lock file or temporary directory beside it, or inside them
local function held_beside(hash, index, dir)
  local owner = redis.call('HGET', hash, dir .. '.lock')
  if owner and owner ~= id then return {owner, dir .. '.lock'} end
  return held_from(hash, index, dir .. '.lock/') or held_from(hash, index, dir .. '.building-')
end
local function builder_at(path)
  local owner = redis.call('HGET', KEYS[5], path)
  if owner then return owner end
  for _, pattern in ipairs({'^(.*)%.lock$', '^(.*)%.building%-%d+$'}) do
    local dir = string.match(path, pattern)
    if dir then
      owner = redis.call('HGET', KEYS[5], dir)
      if owner then return owner end
    end
  end
  return nil
end
if new == '' and build == '' then
elseif redis.call('EXISTS', KEYS[7]) == 0 then
  local prefix = string.match(KEYS[1], '^(.*):job:[^:]*$')
  for _, job in ipairs(redis.call('ZRANGE', KEYS[2], 0, -1)) do
    local _, dir = claimed(prefix .. ':job:' .. job)
    if dir then
      redis.call('HSETNX', KEYS[5], dir, job)
      redis.call('ZADD', KEYS[6], 0, dir)
    end
  end
  redis.call('SET', KEYS[7], '1')
end
for _, keys in ipairs({{KEYS[3], KEYS[4]}, {KEYS[5], KEYS[6]}}) do
  if (new ~= '' or build ~= '') and redis.call('EXISTS', keys[2]) == 0 then
    for _, dir in ipairs(redis.call('HKEYS', keys[1])) do redis.call('ZADD', keys[2], 0, dir) end
  end
end
-- the first claim (not this job's) at `path` or a directory above it, as {owner, directory, kind}:
-- an out_dir's is `out_kind`, a build's (but at `skip`) `build_kind`
local function claim_above(path, out_kind, build_kind, skip)
  while path ~= '' do
    local owner = redis.call('HGET', KEYS[3], path)
    if owner and owner ~= id then return {owner, path, out_kind} end
    local builder = path ~= skip and builder_at(path)
    if builder and builder ~= id then return {builder, path, build_kind} end
    path = parent(path)
  end
  return nil
end
if build ~= '' then
  local above = claim_above(build, 'build_meets_out_dir', 'build_in_build', build)
  if above then return above end
  local inner = held_inside(KEYS[3], KEYS[4], build) or held_beside(KEYS[3], KEYS[4], build)
  if inner then return {inner[1], inner[2], 'build_meets_out_dir'} end
  inner = held_inside(KEYS[5], KEYS[6], build) or held_beside(KEYS[5], KEYS[6], build)
  if inner then return {inner[1], inner[2], 'build_in_build'} end
end
if new ~= '' then
  local above = claim_above(new, 'out_dir', 'in_build', nil)
  if above then return above end
  local inner = held_inside(KEYS[3], KEYS[4], new)
  if inner then return {inner[1], inner[2], 'out_dir'} end
  inner = held_inside(KEYS[5], KEYS[6], new)
  if inner then return {inner[1], inner[2], 'holds_build'} end
  redis.call('HSET', KEYS[3], new, id)
  redis.call('ZADD', KEYS[4], 0, new)
end
if build ~= '' then
  redis.call('HSETNX', KEYS[5], build, id)
  redis.call('ZADD', KEYS[6], 0, build)
end
redis.call('HSET', KEYS[1], '_claims', cjson.encode({new, build}))
for i = 5, #ARGV, 2 do
  redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1])
end
redis.call('ZADD', KEYS[2], ARGV[2], ARGV[1])
return ''
"""


def relation(path: str, other: str) -> str:
    """How directory `path` meets directory `other`: "is", "lies inside" or "holds"."""
    if path == other:
        return "is"
    return "lies inside" if path.startswith(other.rstrip("/") + "/") else "holds"


class OutDirTaken(ValueError):
    """A new job's out_dir or toy build directory meets another job's claim (`kind`, one of
    `KINDS`; the registry's create script says when): `owner`'s directory `claimed`. `field` is the
    config field the refusal names."""

    KINDS = {"out_dir": "out_dir", "in_build": "out_dir", "holds_build": "out_dir",
             "build_meets_out_dir": "policy.cache_dir", "build_in_build": "policy.cache_dir"}

    def __init__(self, out_dir: str | None, owner: str, claimed: str | None = None, kind: str = "out_dir",
                 build_dir: str | None = None):
        super().__init__(out_dir, owner, claimed, kind)
        self.out_dir, self.owner, self.claimed = out_dir, owner, claimed or out_dir
        self.kind, self.build_dir = kind, build_dir

    @property
    def field(self) -> str:
        return self.KINDS[self.kind]

    @property
    def relation(self) -> str:
        """How the refused directory (the out_dir, or the build directory) meets `claimed`."""
        return relation(self.out_dir if self.field == "out_dir" else self.build_dir, self.claimed)

    @property
    def whose(self) -> str:
        """What follows the refused directory: "is job X's", or "holds" / "lies inside" "job X's out_dir
        D", or the same of job X's toy build directory."""
        if self.kind in ("in_build", "holds_build", "build_in_build"):
            return f"{self.relation} {self.claimed}, which job {self.owner}'s toy policy build uses"
        if self.relation == "is":
            return f"is job {self.owner}'s" + ("" if self.field == "out_dir" else f" out_dir {self.claimed}")
        return f"{self.relation} job {self.owner}'s out_dir {self.claimed}"

    def __str__(self) -> str:
        if self.field == "out_dir":
            return f"out_dir {self.out_dir} {self.whose}"
        return f"the toy policy build directory {self.build_dir} {self.whose}"


class JobRegistry:
    """Job records and metric series in Redis under `prefix`; see the module docstring."""

    def __init__(self, client: redis.Redis, prefix: str = "qsgrpo", retries: int = 8,
                 backoff_s: float = 0.05, max_backoff_s: float = 2.0):
        if retries < 0 or backoff_s < 0 or max_backoff_s < backoff_s:
            raise ValueError("need retries >= 0 and 0 <= backoff_s <= max_backoff_s")
        self._client = client
        self._prefix = prefix
        self._retries, self._backoff_s, self._max_backoff_s = retries, backoff_s, max_backoff_s
        self._transition_script = client.register_script(_TRANSITION_LUA)
        self._create_script = client.register_script(_CREATE_LUA)
        self._write_script = client.register_script(_WRITE_LUA)
        self._delete_script = client.register_script(_DELETE_LUA)

    @classmethod
    def from_url(cls, url: str, prefix: str = "qsgrpo", socket_timeout_s: float = 5.0,
                 **retry_options) -> "JobRegistry":
        """Connect lazily to `url`; `retry_options` go to `__init__`."""
        client = redis.Redis.from_url(url, socket_timeout=socket_timeout_s,
                                      socket_connect_timeout=socket_timeout_s, retry=Retry(NoBackoff(), 0))
        return cls(client, prefix, **retry_options)

    def close(self) -> None:
        self._client.close()

    def _job_key(self, job_id: str) -> str:
        return f"{self._prefix}:job:{job_id}"

    def _call(self, op: Callable[[], T]) -> T:
        return call_with_backoff(lambda _attempt: op(), self._retries, self._backoff_s, self._max_backoff_s)

    def ping(self, retry: bool = True) -> bool:
        """True if Redis answers; without `retry`, one attempt (for health checks)."""
        return bool(self._call(self._client.ping) if retry else self._client.ping())

    def create(self, config: dict[str, Any], name: str, iterations: int, job_id: str | None = None,
               out_dir: str | None = None, build_dir: str | None = None) -> JobRecord:
        """Store a new queued job and index it; returns the record. With `out_dir`, the job also
        claims it, atomically: OutDirTaken (and nothing stored) if another job holds it, a directory
        inside it or one it lies inside, or if it meets a claimed toy build directory. With
        `build_dir` (where the job builds its toy policy, which a build replaces whole), the job
        claims that too, shared with every job that builds there: refused where it meets another
        job's out_dir or lies inside or holds another build directory (`_CREATE_LUA`)."""
        now = time.time()
        record = JobRecord(id=job_id or new_job_id(), name=name, state="queued", config=config,
                           iterations=iterations, created_at=now, updated_at=now)
        pairs = [item for field in _encode(record.model_dump()).items() for item in field]
        keys = [self._job_key(record.id), f"{self._prefix}:jobs", f"{self._prefix}:out_dirs",
                f"{self._prefix}:out_dirs:index", f"{self._prefix}:builds", f"{self._prefix}:builds:index",
                f"{self._prefix}:builds:filled"]
        taken = self._call(lambda: self._create_script(keys=keys, args=[record.id, now, out_dir or "", build_dir or "",
                                                                        *pairs]))
        if taken:
            owner, claimed, kind = (_text(v) for v in taken)
            raise OutDirTaken(out_dir, owner, claimed, kind, build_dir)
        return record

    def get(self, job_id: str) -> JobRecord:
        raw = self._call(lambda: self._client.hgetall(self._job_key(job_id)))
        if not raw:
            raise JobNotFound(job_id)
        return self._decode(raw)

    @staticmethod
    def _decode(raw: dict) -> JobRecord:
        fields = {_text(k): _text(v) for k, v in raw.items()}
        for hidden in ("_op", "_claims"):
            fields.pop(hidden, None)
        return JobRecord.model_validate({name: json.loads(value) for name, value in fields.items()})

    def list(self, limit: int = 100, offset: int = 0) -> list[JobRecord]:
        """Jobs newest first."""
        return self._records(self._call(lambda: self._client.zrevrange(f"{self._prefix}:jobs", offset,
                                                                         offset + limit - 1)))

    def list_after(self, limit: int, cursor: tuple[float, str] | None = None
                   ) -> tuple[list[JobRecord], tuple[float, str] | None]:
        """Up to `limit` jobs newest first, from just after `cursor` (from the newest where None), and
        the cursor to pass for the next ones (None once the listing has ended). A cursor is the index
        position (creation time, id) of the last job read; unlike an offset, it does not shift when
        jobs are created or deleted between two calls, which repeated or skipped a job of one
        listing by state (`JobService.list`; found by review)."""
        key = f"{self._prefix}:jobs"

        def read() -> list[tuple[bytes, float]]:
            if cursor is None:
                return self._client.zrevrange(key, 0, limit - 1, withscores=True)
            score, last = cursor
            ties = self._client.zcount(key, score, score)  # the index orders ties by id, descending
            pairs = self._client.zrevrangebyscore(key, score, "-inf", start=0, num=limit + ties, withscores=True)
            return [(m, s) for m, s in pairs if s < score or _text(m) < last][:limit]

        pairs = self._call(read)
        after = (pairs[-1][1], _text(pairs[-1][0])) if len(pairs) == limit else None
        return self._records([m for m, _ in pairs]), after

    def _records(self, ids: list) -> list[JobRecord]:
        """The records of `ids`, in their order, less those gone or unreadable."""
        def read() -> list:
            pipe = self._client.pipeline(transaction=False)
            for job_id in ids:
                pipe.hgetall(self._job_key(_text(job_id)))
            return pipe.execute()

        records = []
        for job_id, raw in zip(ids, self._call(read)):
            if not raw:
                continue
            try:
                records.append(self._decode(raw))
            except ValueError as exc:  # one unreadable record must not hide every other job
                log.warning("job record %s is unreadable, left out of the list: %s", _text(job_id), exc)
        return records

    def transition(self, job_id: str, from_states: Iterable[str], to_state: JobState | None, *,
                   where: dict[str, Any] | None = None, op: str | None = None, **fields: Any) -> bool:
        """Set `state = to_state` (and `fields`; `to_state` None: `fields` alone) iff the job is in
        `from_states` and each field named in `where` holds its value; False otherwise. `op` names the
        write (a fresh id if not given): the same `op` again, after a reply lost with the write
        applied, is True, not a conflict with its own write; a caller that retries a transition
        itself passes one `op` to every try. `op=""` marks nothing (and the job keeps its last mark)."""
        allowed = [json.dumps(s) for s in from_states]
        conditions = _encode(where or {})
        state = {} if to_state is None else {"state": to_state}
        changes = _encode({**state, "updated_at": time.time(), **fields})
        args = [uuid.uuid4().hex if op is None else op, len(allowed), *allowed, len(conditions)]
        for name, value in [*conditions.items(), *changes.items()]:
            args += [name, value]
        result = self._call(lambda: self._transition_script(keys=[self._job_key(job_id)], args=args))
        if result == -1:
            raise JobNotFound(job_id)
        return result == 1

    def end_unsuccessful(self, job_id: str, from_states: Iterable[str], error: str, *,
                         where: dict[str, Any] | None = None, op: str | None = None,
                         **fields: Any) -> JobState | None:
        """End the job `cancelled` if its cancel flag stands, else `failed` with `error`, iff it is in
        `from_states` and holds `where`; the state set, or None if neither applied. The flag is read in
        the same step as each write, never before it: a cancel that lands between a read and the write
        would otherwise end the job `failed`. The flag only rises while a job is active, so the third
        try covers a cancel that lands between the first two. `op` as for `transition`: a call retried
        with the same `op` after a lost reply returns the state its first call set."""
        op = op or uuid.uuid4().hex
        for n, flagged in enumerate((True, False, True)):
            to_state: JobState = "cancelled" if flagged else "failed"
            extra = {} if flagged else {"error": error}
            if self.transition(job_id, from_states, to_state, where={**(where or {}), "cancel_requested": flagged},
                               op=f"{op}:{n}", **extra, **fields):
                return to_state
        return None

    def update(self, job_id: str, **fields: Any) -> None:
        """Overwrite `fields` of an existing job (no state check)."""
        self._write(job_id, fields)

    def record_iteration(self, job_id: str, step: int, metrics: dict[str, Any], drop_later: bool = False) -> None:
        """Store iteration `step`'s metrics in the series and as the job's latest step and metrics.
        `drop_later`: also remove the series' steps after `step` (a resumed driver's first iteration:
        those came from the attempt whose work after its last checkpoint was thrown away).

        Non-finite floats are stored as null (JSON has no NaN); numpy/torch scalars as numbers.
        """
        entry = {"step": step, **jsonable(metrics)}
        self._write(job_id, {"step": step, "metrics": entry}, drop_after=step if drop_later else None,
                    series=(step, json.dumps(entry, allow_nan=False)))

    def drop_steps_after(self, job_id: str, step: int) -> None:
        """Remove the series' steps after `step` and make `step` the job's latest, with its metrics (or
        none): a resumed attempt continues from its checkpoint at `step`, so what the thrown-away
        attempt recorded after it is gone, even if the resumed one never records an iteration."""
        if step > 0:
            self._write(job_id, {"step": step}, drop_after=step, metrics_from=step)
        else:
            self._write(job_id, {"step": step, "metrics": {}}, drop_after=step)

    def _write(self, job_id: str, fields: dict[str, Any], drop_after: int | None = None,
               series: tuple[int, str] | None = None, metrics_from: int | None = None) -> None:
        """`_WRITE_LUA`: `fields` (and `updated_at`) into the job's hash, the series' steps after
        `drop_after` removed, `series` = (step, entry JSON) stored, the job's metrics set to the series'
        entry at `metrics_from`, all in one step and only if the job exists (JobNotFound otherwise)."""
        key = self._job_key(job_id)
        step, entry = (str(series[0]), series[1]) if series else ("", "")
        args = ["" if drop_after is None else str(drop_after), step, entry,
                "" if metrics_from is None else str(metrics_from)]
        for name, value in _encode({**fields, "updated_at": time.time()}).items():
            args += [name, value]
        if self._call(lambda: self._write_script(keys=[key, f"{key}:metrics"], args=args)) == -1:
            raise JobNotFound(job_id)

    def metrics(self, job_id: str) -> list[dict[str, Any]]:
        """The per-iteration series, ordered by step."""
        raw = self._call(lambda: self._client.hgetall(f"{self._job_key(job_id)}:metrics"))
        return [json.loads(_text(raw[k])) for k in sorted(raw, key=lambda k: int(_text(k)))]

    def delete(self, job_id: str, from_states: Iterable[str], *, keys: Iterable[str] = (),
               key_prefixes: Iterable[str] = (), op: str | None = None) -> bool:
        """Remove the job iff it is in `from_states`, in one step (`_DELETE_LUA`): its record, its metrics
        series, its place in the listing, its claims and `keys` (what else the job kept in this Redis);
        False, with nothing removed, in any other state; JobNotFound if there is no such job. Its out_dir
        claim goes; its toy build claim passes to the earliest other job that builds there (the build
        stays on disk for them), and goes where none does. Then every key starting with one of
        `key_prefixes` goes too (keys a job made one by one, such as its buffer's offer tokens), by SCAN,
        so not in that step: a job that no longer exists makes none. `op` as for `transition`: a retry
        after a lost reply is True, not missing."""
        job_key = self._job_key(job_id)
        all_keys = [job_key, f"{job_key}:metrics", f"{self._prefix}:jobs", f"{self._prefix}:out_dirs",
                    f"{self._prefix}:out_dirs:index", f"{job_key}:deleted", f"{self._prefix}:builds",
                    f"{self._prefix}:builds:index", *keys]
        args = [op or uuid.uuid4().hex, DELETE_MARK_TTL_S, job_id, *(json.dumps(s) for s in from_states)]
        result = self._call(lambda: self._delete_script(keys=all_keys, args=args))
        if result == -1:
            raise JobNotFound(job_id)
        if result == 1:
            for prefix in key_prefixes:
                self._call(lambda prefix=prefix: self._delete_prefixed(prefix))
        return result == 1

    def _delete_prefixed(self, prefix: str, batch: int = 500) -> None:
        """DEL every key starting with `prefix`, `batch` at a time (idempotent, so a retry may repeat it)."""
        pattern = re.sub(r"([*?\[\]\\])", r"\\\1", prefix) + "*"
        found = []
        for key in self._client.scan_iter(match=pattern, count=batch):
            found.append(key)
            if len(found) == batch:
                self._client.delete(*found)
                found = []
        if found:
            self._client.delete(*found)

    def request_cancel(self, job_id: str) -> bool:
        """Raise the job's cancel flag iff it is active, in one step; whether it did. (An unchecked
        write raised it on a job whose driver had ended since the caller read it: a finished job
        kept a flag that only an active one may hold, and the cancel answered 200, not 409; found by
        review.)"""
        # It marks no op: the job's last transition keeps its mark, by which a retry of it (its reply
        # lost, a driver's start, say) knows its own write (found by review: the flag's mark made that
        # retry a conflict, and the driver exited as if another had started).
        return self.transition(job_id, ACTIVE_STATES, None, op="", cancel_requested=True)

    def cancel_requested(self, job_id: str) -> bool:
        raw = self._call(lambda: self._client.hget(self._job_key(job_id), "cancel_requested"))
        if raw is None:
            raise JobNotFound(job_id)
        return bool(json.loads(_text(raw)))
