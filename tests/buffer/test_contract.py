"""One contract suite for every HighQualityBuffer (SPEC 4), run on memory and on a real Redis."""
from __future__ import annotations

import json
import math
import multiprocessing
import queue
import sys
import threading
import time
import uuid

import pytest

from buffer.base import BufferEntry
from buffer.memory import MemoryBuffer, MemoryStore

DELTA = 1.8


def entry(sample_id="s0", reward=2.0, text="resp", token_ids=(1, 2, 3), version=3, created_at=1.5):
    return BufferEntry(sample_id, text, list(token_ids), reward, version, created_at)


class Backend:
    """Makes buffers on one shared store (memory) or one server (redis), as a job would."""

    def __init__(self, kind, url=None):
        self.kind, self.url = kind, url
        self.store = MemoryStore()
        self.prefix = uuid.uuid4().hex[:8]  # keeps tests apart on the session-wide server
        self.made = []

    def make(self, namespace="job", threshold=DELTA):
        ns = f"{self.prefix}-{namespace}"
        if self.kind == "memory":
            buf = MemoryBuffer(ns, threshold, store=self.store)
        else:
            from buffer.redis_buffer import RedisBuffer

            buf = RedisBuffer.from_url(self.url, ns, threshold)
        self.made.append(buf)
        return buf


@pytest.fixture(params=["memory", "redis"])
def backend(request):
    if request.param == "memory":
        yield Backend("memory")
        return
    back = Backend("redis", request.getfixturevalue("redis_server"))
    yield back
    for buf in back.made:
        buf.clear()
        buf.close()


def test_empty_buffer(backend):
    buf = backend.make()
    assert buf.get("nope") is None
    assert len(buf) == 0 and buf.items() == [] and buf.get_many(["a", "b"]) == {}
    assert buf.get_many([]) == {}


def test_round_trip_keeps_every_field(backend):
    buf = backend.make()
    e = entry("ξ-7", 2.123456789012345, "<think_step>车道 \"quoted\"\n</think_step>", [0, 5, 99999], 12, 1.7e9 + 0.25)
    assert buf.offer(e) is True
    got = buf.get("ξ-7")
    assert got == e and got is not e
    got.token_ids.append(4)  # readers get copies: mutating one changes nothing stored
    assert buf.get("ξ-7").token_ids == [0, 5, 99999]


def test_threshold_rejection(backend):
    buf = backend.make(threshold=DELTA)
    assert buf.offer(entry("a", reward=1.79999)) is False
    assert buf.get("a") is None
    assert buf.offer(entry("a", reward=DELTA)) is True  # >= delta_hq is enough
    for bad in (float("nan"), float("inf"), -float("inf")):
        assert buf.offer(entry("b", reward=bad)) is False
    assert buf.get("b") is None and len(buf) == 1


def test_only_strictly_higher_replaces(backend):
    buf = backend.make()
    assert buf.offer(entry("s", 1.9, "first")) is True
    assert buf.offer(entry("s", 1.9, "equal")) is False
    assert buf.offer(entry("s", 1.85, "lower")) is False
    assert buf.get("s").text == "first"
    assert buf.offer(entry("s", 2.0, "higher", version=9)) is True
    assert (buf.get("s").text, buf.get("s").version) == ("higher", 9)


def test_comparison_is_exact_on_doubles(backend):
    buf = backend.make(threshold=0.3)
    x = 0.1 + 0.2  # 0.30000000000000004: not equal to 0.3, and repr must survive the round trip
    assert buf.offer(entry("s", x, "x")) is True
    assert buf.offer(entry("s", x, "same")) is False
    assert buf.offer(entry("s", math.nextafter(x, math.inf), "one ulp up")) is True
    assert buf.get("s").text == "one ulp up"
    assert buf.offer(entry("t", math.nextafter(0.3, 0.0))) is False  # one ulp under the threshold


def test_get_many_items_len_clear(backend):
    buf = backend.make()
    for i in (3, 1, 2):
        assert buf.offer(entry(f"s{i}", 1.8 + i / 10, text=f"r{i}"))
    assert len(buf) == 3
    assert [k for k, _ in buf.items()] == ["s1", "s2", "s3"]
    assert [e.text for _, e in buf.items()] == ["r1", "r2", "r3"]
    many = buf.get_many(["s2", "missing", "s3"])
    assert set(many) == {"s2", "s3"} and many["s2"].text == "r2"
    buf.clear()
    assert len(buf) == 0 and buf.get("s1") is None


def test_namespace_isolation(backend):
    a, b = backend.make("job-a"), backend.make("job-b", threshold=2.1)
    assert a.offer(entry("s", 2.0, "from a")) is True
    assert b.get("s") is None and len(b) == 0
    assert b.offer(entry("s", 2.0, "from b")) is False  # b's own threshold
    assert b.offer(entry("s", 2.15, "from b")) is True
    assert a.offer(entry("s", 1.9, "lower in a")) is False  # compared with a's entry only
    a.clear()
    assert a.get("s") is None and b.get("s").text == "from b"


def test_malformed_entries_raise(backend):
    buf = backend.make()
    with pytest.raises(ValueError):
        buf.offer(entry(sample_id="", reward=2.0))
    with pytest.raises(ValueError):
        buf.offer(entry(token_ids=[1, "2"], reward=2.0))
    assert len(buf) == 0


@pytest.mark.parametrize("field, value", [("version", 3.0), ("version", True), ("text", 5), ("created_at", "now"),
                                          ("token_ids", "12"), ("sample_id", 7), ("text", "step \ud83d"),
                                          ("sample_id", "s\udc00")])
def test_an_entry_that_could_not_be_read_back_is_refused_and_the_namespace_stays_readable(backend, field, value):
    """A review: `offer` stored an entry `from_json` refuses (a float version), and from then on every
    `get_many` and `items` of its namespace raised, the iteration-start read and the checkpoint's
    snapshot included. `offer` now checks the same types as the read."""
    buf = backend.make()
    assert buf.offer(entry(sample_id="good", reward=2.0))
    bad = entry(sample_id="bad", reward=2.0)
    setattr(bad, field, value)
    with pytest.raises(ValueError, match=field):
        buf.offer(bad)
    assert [sid for sid, _ in buf.items()] == ["good"] and set(buf.get_many(["good", "bad"])) == {"good"}


ROUNDS = 40


def _race_values(writer: int) -> list[float]:
    """Round k: every writer offers 1.75 + 0.01 k plus 0, 1 or 2 thousandths (so rewards tie
    across writers); the first rounds lie under delta_hq."""
    return [round(1.75 + 0.01 * k + 0.001 * (writer % 3), 6) for k in range(ROUNDS)]


def _writer(buf, values, text, barrier, out):
    """All writers offer at once, round by round; after each offer read the stored reward back."""
    log = []
    for v in values:
        barrier.wait()
        ok = buf.offer(entry("hot", v, text=text, version=int(v * 1000)))
        current = buf.get("hot")
        log.append((v, ok, None if current is None else current.reward))
    out.put((text, log))


def _race_threads(buf, writers):
    """Threads, with frequent GIL switches to force interleavings."""
    out, barrier = queue.Queue(), threading.Barrier(writers)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        workers = [threading.Thread(target=_writer, args=(buf, _race_values(w), f"w{w}", barrier, out))
                   for w in range(writers)]
        for t in workers:
            t.start()
        for t in workers:
            t.join()
    finally:
        sys.setswitchinterval(old)
    return [out.get() for _ in range(writers)]


def _race_processes(url, namespace, writers):
    """Processes, each with its own client and connection."""
    from buffer.redis_buffer import RedisBuffer

    ctx = multiprocessing.get_context("fork")
    out, barrier = ctx.Queue(), ctx.Barrier(writers)

    def run(w):
        buf = RedisBuffer.from_url(url, namespace, DELTA)
        _writer(buf, _race_values(w), f"w{w}", barrier, out)

    workers = [ctx.Process(target=run, args=(w,)) for w in range(writers)]
    for p in workers:
        p.start()
    results = [out.get(timeout=60) for _ in workers]
    for p in workers:
        p.join(timeout=30)
    assert all(p.exitcode == 0 for p in workers)
    return results


def test_eight_concurrent_writers_keep_the_maximum(backend):
    buf = backend.make()
    if backend.kind == "memory":
        results = _race_threads(buf, 8)
    else:
        results = _race_processes(backend.url, buf.namespace, 8)
    written = [v for _, log in results for v, _, _ in log]
    wins = [v for _, log in results for v, ok, _ in log if ok]
    best = max(written)
    stored = buf.get("hot")
    assert stored.reward == best and len(buf) == 1
    # Each success strictly raised the stored reward: no value wins twice, none under delta_hq.
    assert len(wins) == len(set(wins)) and min(wins) >= DELTA and best in wins
    winners = [text for text, log in results if (best, True) in [(v, ok) for v, ok, _ in log]]
    assert winners == [stored.text] and stored.version == int(best * 1000)
    for _, log in results:  # every writer saw the stored reward only rise, never below its own win
        seen = [s for _, _, s in log if s is not None]
        assert seen == sorted(seen)
        assert all(s >= v for v, ok, s in log if ok)


def test_redis_stores_plain_json(redis_server):
    import redis

    from buffer.redis_buffer import RedisBuffer

    ns = f"json-{uuid.uuid4().hex[:8]}"
    buf = RedisBuffer.from_url(redis_server, ns, DELTA)
    e = entry("s1", 2.05, "τ text", [7, 8], 4, 123.0)
    assert buf.offer(e)
    raw = redis.Redis.from_url(redis_server).hget(f"qsgrpo:hq:{ns}", "s1")
    assert not raw.startswith(b"\x80")  # not a pickle
    assert json.loads(raw) == {"sample_id": "s1", "text": "τ text", "token_ids": [7, 8],
                               "reward": 2.05, "version": 4, "created_at": 123.0}
    assert buf.key == f"qsgrpo:hq:{ns}"
    buf.clear()


def test_redis_persists_across_restart_and_reconnects(redis_launcher):
    from buffer.redis_buffer import RedisBuffer

    server = redis_launcher(aof=True)
    buf = RedisBuffer.from_url(server.url, "durable", DELTA)
    for i in range(5):
        assert buf.offer(entry(f"s{i}", 1.9 + i / 100, text=f"r{i}"))
    before = buf.items()
    port, data_dir = server.port, server.dir
    server.kill()  # SIGKILL: only the fsynced AOF survives
    server.restart()
    assert (server.port, server.dir) == (port, data_dir)
    assert buf.items() == before  # the same client object reconnects transparently
    assert buf.offer(entry("s0", 2.1, "newer")) and buf.get("s0").text == "newer"
    fresh = RedisBuffer.from_url(server.url, "durable", DELTA)
    assert len(fresh) == 5 and fresh.get("s0").reward == 2.1


def test_redis_rides_out_a_short_outage(redis_launcher):
    from buffer.redis_buffer import RedisBuffer

    server = redis_launcher(aof=True)
    buf = RedisBuffer.from_url(server.url, "outage", DELTA, retries=8, backoff_s=0.05, max_backoff_s=0.4)
    assert buf.offer(entry("s", 2.0))
    server.kill()
    restarter = threading.Timer(0.6, server.start)
    restarter.start()
    t0 = time.monotonic()
    got = buf.get("s")  # refused while down; retried with backoff until the server is back
    restarter.join()
    assert got is not None and got.reward == 2.0
    assert time.monotonic() - t0 >= 0.5


def test_redis_retries_are_bounded(redis_launcher):
    import redis

    from buffer.redis_buffer import RedisBuffer

    server = redis_launcher(aof=False)
    buf = RedisBuffer.from_url(server.url, "gone", DELTA, retries=3, backoff_s=0.05, max_backoff_s=0.1)
    server.kill()
    t0 = time.monotonic()
    with pytest.raises(redis.exceptions.ConnectionError):
        buf.get("s")
    elapsed = time.monotonic() - t0
    assert 0.05 + 0.1 + 0.1 <= elapsed < 3.0  # three sleeps, then the error surfaces


@pytest.mark.parametrize("outage_s", [0.0, 0.05, 0.06, 1.0, 7.15, 7.2, 60.0, 600.0])
def test_retries_for_an_outage_are_the_fewest_whose_backoffs_last_it(outage_s):
    from buffer.redis_buffer import retries_for

    def waited(n):  # the backoffs before retries 1..n: 0.05 s doubling, at most 2 s each
        return sum(min(0.05 * 2 ** i, 2.0) for i in range(n))

    n = retries_for(outage_s)
    assert waited(n) >= outage_s - 1e-9 and (n == 0 or waited(n - 1) < outage_s)
    assert retries_for(7.15) == 8 and retries_for(60.0) == 35  # the old default; buffer.outage_s's
    with pytest.raises(ValueError, match="backoff_s"):  # a backoff of 0 never adds up (it looped for good)
        retries_for(1.0, backoff_s=0.0)


@pytest.mark.parametrize("outage_s, rides_out", [(4.0, True), (1.0, False)])
def test_a_jobs_redis_buffer_rides_out_an_outage_of_its_outage_s(redis_launcher, outage_s, rides_out):
    """`buffer.outage_s` sets how long a job's buffer (`qsgrpo.local.make_buffer`) keeps trying a
    Redis that refuses connections: the default retries gave up after about 7 s, and the rollout
    with them, while a container's restart with an AOF reload can take longer (found by review)."""
    import redis

    from qsgrpo.config import JobConfig
    from qsgrpo.local import make_buffer

    assert JobConfig().buffer.outage_s == 60.0
    server = redis_launcher(aof=True)
    job = JobConfig.model_validate({"buffer": {"backend": "redis", "url": server.url, "outage_s": outage_s,
                                               "namespace": f"outage-{uuid.uuid4().hex[:8]}"}})
    buf = make_buffer(job)
    assert buf.offer(entry("s", 2.5))
    server.kill()
    restarter = threading.Timer(2.5, server.start)
    restarter.start()
    t0 = time.monotonic()
    try:
        if rides_out:
            assert buf.offer(entry("s", 2.7, "after")) and time.monotonic() - t0 >= 2.4
        else:
            with pytest.raises(redis.exceptions.ConnectionError):
                buf.offer(entry("s", 2.7, "after"))
            assert 1.0 <= time.monotonic() - t0 < 2.4
    finally:
        restarter.join()
    assert buf.get("s").text == ("after" if rides_out else "resp")
    buf.close()


def test_backoff_doubles_up_to_its_cap_and_retries_only_connection_errors(monkeypatch):
    import redis

    from buffer import redis_buffer

    slept: list[float] = []
    monkeypatch.setattr(redis_buffer.time, "sleep", slept.append)
    attempts: list[int] = []

    def down(attempt):
        attempts.append(attempt)
        raise redis.exceptions.ConnectionError("down")

    with pytest.raises(redis.exceptions.ConnectionError):
        redis_buffer.call_with_backoff(down, retries=4, backoff_s=0.05, max_backoff_s=0.1)
    assert attempts == [0, 1, 2, 3, 4] and slept == [0.05, 0.1, 0.1, 0.1]  # doubled, then held at the cap
    slept.clear()
    assert redis_buffer.call_with_backoff(lambda a: a if a == 2 else down(a), 5, 0.05, 1.0) == 2
    assert slept == [0.05, 0.1]

    def broken(attempt):
        attempts.append(attempt)
        raise redis.exceptions.ResponseError("a script error is not retried")

    attempts.clear()
    with pytest.raises(redis.exceptions.ResponseError):
        redis_buffer.call_with_backoff(broken, 4, 0.05, 0.1)
    assert attempts == [0]


def test_an_offer_token_outlives_every_retry_of_its_offer():
    """The module's rule for OFFER_TOKEN_TTL_S, with the default retries: every attempt may wait out
    its connect and socket timeouts, plus the backoffs between attempts."""
    import inspect

    from buffer.redis_buffer import OFFER_TOKEN_TTL_S, RedisBuffer

    init = inspect.signature(RedisBuffer.__init__).parameters
    retries, backoff, cap = (init[k].default for k in ("retries", "backoff_s", "max_backoff_s"))
    timeout = inspect.signature(RedisBuffer.from_url).parameters["socket_timeout_s"].default
    backoffs = sum(min(backoff * 2 ** i, cap) for i in range(retries))
    assert OFFER_TOKEN_TTL_S >= (retries + 1) * 2 * timeout + backoffs  # about 97 s with the defaults


class LosesReplies:
    """The offer script of a RedisBuffer, with chosen replies lost after Redis has run the script
    (`after` = True) or before it reaches Redis (False); `meanwhile` runs where the reply is lost."""

    def __init__(self, script, plan, meanwhile=lambda: None):
        self.script, self.plan, self.meanwhile, self.calls = script, list(plan), meanwhile, 0

    def __call__(self, keys, args):
        import redis

        self.calls += 1
        after = self.plan.pop(0) if self.plan else None
        if after is False:
            raise redis.exceptions.ConnectionError("lost on the way")
        reply = self.script(keys=keys, args=args)
        if after:
            self.meanwhile()
            raise redis.exceptions.ConnectionError("reply lost")
        return reply


def test_redis_offer_whose_reply_was_lost_reports_what_it_did(redis_server):
    """A retried offer answers for the call, not for what is stored by then: it reports True if an
    earlier attempt stored it, even once a higher reward has replaced it, and False if none did."""
    import redis

    from buffer.redis_buffer import OFFER_TOKEN_TTL_S, RedisBuffer, offer_token_prefix

    ns = f"lost-{uuid.uuid4().hex[:8]}"
    buf = RedisBuffer.from_url(redis_server, ns, DELTA, backoff_s=0.01)
    rival = RedisBuffer.from_url(redis_server, ns, DELTA)
    try:
        script = buf._offer_script
        beaten = LosesReplies(script, [True], meanwhile=lambda: rival.offer(entry("s", 2.5, "rival")))
        buf._offer_script = beaten
        assert buf.offer(entry("s", 2.0, "ours")) is True and beaten.calls == 2
        assert buf.get("s").text == "rival"

        buf._offer_script = LosesReplies(script, [True, True])  # two lost replies, then the answer
        assert buf.offer(entry("t", 2.0, "twice")) is True and buf.get("t").text == "twice"

        buf._offer_script = LosesReplies(script, [False])  # never ran: the retry stores it
        assert buf.offer(entry("u", 2.0, "late")) is True and buf.get("u").text == "late"

        buf._offer_script = LosesReplies(script, [True])  # ran and stored nothing: still False
        assert buf.offer(entry("s", 2.2, "below the rival")) is False and buf.get("s").text == "rival"

        tokens = [k for k in redis.Redis.from_url(redis_server).scan_iter(f"{offer_token_prefix(buf.namespace)}*")]
        assert len(tokens) == 4  # one per call that stored (three here, one the rival's), each expiring
        assert all(0 < redis.Redis.from_url(redis_server).ttl(k) <= OFFER_TOKEN_TTL_S for k in tokens)
        assert {i for i, _ in buf.items()} == {"s", "t", "u"}  # the tokens are not entries
    finally:
        buf.clear()
        buf.close()
        rival.close()


def test_a_namespaces_offer_token_prefix_starts_no_other_namespaces_keys(redis_server):
    """What a job's delete removes by prefix (`offer_token_prefix`) is that namespace's tokens and
    nothing else, whatever the namespaces (the config lets them hold ':'): with tokens named
    `<hash>:offer:<token>`, the hash of `team:offer:x` began with the prefix of `team`."""
    import redis

    from buffer.redis_buffer import RedisBuffer, offer_token_prefix

    base = f"team-{uuid.uuid4().hex[:8]}"
    names = [base, f"{base}:offer:x", f"{base}:offer:", f"{base}x", f"{base}:offe"]
    buffers = [RedisBuffer.from_url(redis_server, n, DELTA) for n in names]
    client = redis.Redis.from_url(redis_server)
    try:
        for buf in buffers:
            assert buf.offer(entry("s", 2.5, buf.namespace))
        for buf in buffers:
            prefix = offer_token_prefix(buf.namespace).encode()
            matched = [k for k in client.scan_iter(count=1000) if k.startswith(prefix)]
            assert len(matched) == 1 and client.type(matched[0]) == b"string"  # its one token, no hash
            assert not any(other.key.encode().startswith(prefix) for other in buffers)
    finally:
        for buf in buffers:
            buf.clear()
            buf.close()
        client.close()


@pytest.mark.parametrize("field, value", [
    ("token_ids", None), ("token_ids", "12"), ("token_ids", [1.7]), ("token_ids", [True]),
    ("version", None), ("version", 1.0), ("version", True), ("reward", "2.1"), ("reward", None),
    ("reward", False), ("sample_id", 5), ("text", None), ("created_at", "now"),
])
def test_a_stored_value_of_another_type_is_a_value_error_naming_its_field(field, value):
    """Every read (memory, Redis, the Ray buffer actor, a checkpoint) parses with `from_json`: a
    value written by something else is refused as malformed, never coerced into an entry."""
    data = {**json.loads(entry().to_json()), field: value}
    with pytest.raises(ValueError, match=field):
        BufferEntry.from_json(json.dumps(data))


def test_entry_json_is_strict():
    e = entry()
    assert BufferEntry.from_json(e.to_json()) == e
    data = json.loads(e.to_json())
    with pytest.raises(ValueError):
        BufferEntry.from_json(json.dumps({**data, "extra": 1}))
    with pytest.raises(ValueError):
        BufferEntry.from_json(json.dumps({k: v for k, v in data.items() if k != "reward"}))
    with pytest.raises(ValueError):
        entry(reward=float("nan")).to_json()
    with pytest.raises(ValueError):
        MemoryBuffer("has space", DELTA)
    with pytest.raises(ValueError):
        MemoryBuffer("ok", float("nan"))


def test_base_and_memory_do_not_import_redis():
    import pathlib
    import subprocess

    code = "import sys, buffer.base, buffer.memory; print('redis' in sys.modules)"
    root = pathlib.Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root)
    assert out.stdout.strip() == "False"


def test_offer_many_is_offer_in_order(backend):
    """Each entry its own compare-and-set, in order: later entries of a sample see earlier ones."""
    buf = backend.make()
    assert buf.offer(entry("kept", 2.5, "stored first")) is True
    batch = [entry("s", 1.9, "first"), entry("s", 1.9, "equal"), entry("t", 1.0, "below delta"),
             entry("s", 2.1, "higher"), entry("kept", 2.4, "lower than stored"), entry("u", float("nan"))]
    assert buf.offer_many(batch) == [True, False, False, True, False, False]
    assert {i: e.text for i, e in buf.items()} == {"kept": "stored first", "s": "higher"}
    assert buf.offer_many([]) == []
    with pytest.raises(ValueError):  # the entries before a malformed one are offered, then it raises
        buf.offer_many([entry("v", 2.0, "before"), entry(sample_id="", reward=2.0), entry("w", 2.0, "after")])
    assert buf.get("v").text == "before" and buf.get("w") is None
