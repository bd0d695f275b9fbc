"""RayRollouts and RayLearner (services/ray_backend.py, services/ray_learner.py) on a local Ray
cluster, with real in-process vLLM engines inside the rollout actors (issue 5, items 1 and 2).

Setup, once for the module: a tiny random Llama (policy.toymodel preset "tiny") with the toy
policy's tokenizer (policy.tokenizer: format tags and <|response|>), trained here on the prompts and
teacher responses of generated samples; six samples from driving.scenes; a new local Ray started
by the `local_ray` fixture of tests/services/conftest.py (`address="local"`: its GCS takes a random
free port, never Redis's 6379, and it ignores any other cluster on the machine); one
`RayRollouts` with two rollout actors (0.5 CPU and a 64 MiB KV cache each) and the "memory" buffer,
i.e. a third, named buffer actor. The tests share that one pool and run in file order: the first
test that uses it needs the actors' engines fresh (it asserts so).

What holds for this engine, measured: requests carry no seed, so vLLM samples from the engine
process's generators, which every actor seeds per shard (`shard_seed`: job seed, version, the
shard's sample ids) before it rolls out. The same seeds give identical outputs in any process; a
different sharding gives different (equally valid) samples. Hence the comparison with the local
worker is made per shard (a fresh local engine per shard, seeded as the actor seeds it), not for
the whole batch through one engine: the same tokens, texts, rewards, branches and group members
exactly, and log-probs equal to fp32 rounding (measured: at most 4.8e-7 apart between an actor and
the test process).
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
import ray
import torch

from actor.worker import RolloutWorker, StaleVersionError
from buffer.base import BufferEntry
from buffer.memory import MemoryBuffer
from driving.rewards import HQ_THRESHOLD, get_reward
from qsgrpo.config import JobConfig
from tests.killers import KillWhenBusy
from services.ray_backend import (RayRollouts, actor_side_buffer, buffer_options, shard_bounds, shard_seed,
                                  shared_buffer)
from services.ray_learner import RayLearner
from services.wire import from_wire

pytestmark = pytest.mark.heavy  # about 2 min (tests/conftest.py, "Order")

JOB = {"name": "raytest", "mode": "qs_grpo", "benchmark": "navsim", "seed": 7, "iterations": 1, "evaluate": False,
       "search": {"k": 2, "b": 2, "d": 2, "max_tokens": 24}, "group": {"g": 3, "topup_rounds": 1},
       "data": {"samples_per_iteration": 4}, "engine": {"max_model_len": 768, "kv_cache_gib": 1 / 16},
       "ray": {"rollout_actors": 2, "cpus_per_actor": 0.5, "learner_cpus": 0.5, "max_actor_restarts": 3}}


def build_random_policy(directory, samples) -> None:
    from driving.prompts import render_prompt
    from driving.teacher import teacher_response
    from policy.tokenizer import special_ids, to_transformers, train_tokenizer
    from policy.toymodel import MODEL_SIZES, init_model, make_config, save_model

    texts = [t for s in samples for t in (render_prompt(s), teacher_response(s))]
    tok = train_tokenizer(texts * 4, vocab_size=512)
    ids = special_ids(to_transformers(tok))
    config = make_config(MODEL_SIZES["tiny"], tok.get_vocab_size(), ids["bos"], ids["eos"], ids["pad"])
    save_model(init_model(config, seed=0), tok, directory)


@pytest.fixture(scope="module")
def samples():
    from driving.scenes import generate_samples

    return generate_samples(6, seed=3)


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> JobConfig:
    return JobConfig.model_validate({**JOB, "out_dir": str(tmp_path_factory.mktemp("rayjob"))})


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory, samples):
    from driving.scenes import generate_samples

    directory = tmp_path_factory.mktemp("policy")
    build_random_policy(directory, samples + generate_samples(30, seed=4))
    return str(directory)


@pytest.fixture(scope="module")
def tokenizer(policy_dir):
    from policy.tokenizer import load_tokenizer

    return load_tokenizer(policy_dir)


@pytest.fixture(scope="module")
def rollouts(local_ray, job, policy_dir):
    started = time.perf_counter()
    pool = RayRollouts(job, policy_dir)
    print(f"two rollout actors with engines: {time.perf_counter() - started:.1f} s")
    yield pool
    pool.close()


def signature(groups) -> list[tuple]:
    """What sampling decides in a group, log-probs aside (compared with a tolerance)."""
    return [(g.sample_id, g.branch, g.short, g.buffer_event,
             [(m.token_ids, m.text, m.reward, m.source, m.version) for m in g.members]) for g in groups]


def max_logprob_gap(groups, others) -> float:
    return max(abs(a - b) for g, h in zip(groups, others) for m, n in zip(g.members, h.members)
               for a, b in zip(m.logprobs, n.logprobs))


def local_groups(job, policy_dir, tokenizer, shard):
    """A one-process RolloutWorker over a fresh engine on one shard, seeded as an actor seeds it."""
    from qsgrpo.local import make_engine
    from qsgrpo.run import seed_everything

    engine = make_engine(job, policy_dir)
    seed_everything(shard_seed(job.seed, 0, [s.sample_id for s in shard]))
    try:
        worker = RolloutWorker(engine, MemoryBuffer(job.name, HQ_THRESHOLD[job.benchmark]), tokenizer, job)
        return worker.rollout(shard, 0)[0], engine.stats().generated_tokens
    finally:
        engine.close()


def teacher_entry(sample, tokenizer, job) -> BufferEntry:
    """The teacher's response to `sample` as a buffer entry (version 0), scored by the job's reward."""
    from driving.teacher import teacher_response
    from policy.prompting import encode_response

    text = teacher_response(sample)
    return BufferEntry(sample.sample_id, text, encode_response(tokenizer, text), get_reward(job.reward_name)(text, sample),
                       0, time.time())


def perturbed(policy_dir, seed: int, scale: float = 0.05) -> dict[str, torch.Tensor]:
    from learner.model import load_policy, state_dict_for_engine

    gen = torch.Generator().manual_seed(seed)
    return {k: v + scale * torch.randn(v.shape, generator=gen) for k, v in
            state_dict_for_engine(load_policy(policy_dir)).items()}


def teacher_forced(policy_dir, weights, groups) -> list[list[float]]:
    """Every member's token log-probs under `weights`, computed by transformers."""
    from learner.model import collate, continuation_logprobs, load_policy

    model = load_policy(policy_dir)
    model.load_state_dict(weights, strict=False)
    out = []
    for g in groups:
        batch = collate([list(g.prompt_ids)] * len(g.members), [list(m.token_ids) for m in g.members],
                        pad_id=0)  # <|pad|> (policy.tokenizer); padding is masked anyway
        with torch.no_grad():
            logp = continuation_logprobs(model, batch)[0]
        out += [logp[i, :len(m.token_ids)].tolist() for i, m in enumerate(g.members)]
    return out


def engine_gap(policy_dir, weights, groups) -> float:
    """Largest gap between the engines' log-probs of the groups' members and transformers' under `weights`."""
    engine = [lp for g in groups for m in g.members for lp in m.logprobs]
    forced = [lp for row in teacher_forced(policy_dir, weights, groups) for lp in row]
    return max(abs(a - b) for a, b in zip(engine, forced))


def test_shards_are_contiguous_and_balanced():
    assert shard_bounds(5, 2) == [(0, 3), (3, 5)]
    assert shard_bounds(6, 4) == [(0, 2), (2, 4), (4, 5), (5, 6)]
    assert shard_bounds(1, 3) == [(0, 1)]
    for n in range(1, 12):
        for parts in range(1, 6):
            bounds = shard_bounds(n, parts)
            assert [i for a, b in bounds for i in range(a, b)] == list(range(n))
            sizes = [b - a for a, b in bounds]
            assert len(bounds) == min(n, parts) and max(sizes) - min(sizes) <= 1


@ray.remote(num_cpus=0)
def offer_elsewhere(job_json: str, buffer_actor: str | None, entries: list[str], many: bool = False) -> list[bool]:
    """Offers from another process, through the buffer a rollout actor would open (`many`: in one
    `offer_many`, as a rollout phase makes them)."""
    buffer = actor_side_buffer(JobConfig.model_validate_json(job_json), buffer_actor)
    if many:
        return buffer.offer_many([BufferEntry.from_json(e) for e in entries])
    return [buffer.offer(BufferEntry.from_json(e)) for e in entries]


@pytest.mark.parametrize("backend", ["memory", "redis"])
def test_every_process_of_a_job_sees_one_buffer(local_ray, backend, request):
    url = request.getfixturevalue("redis_server") if backend == "redis" else "redis://127.0.0.1:1/0"
    job = JobConfig.model_validate({**JOB, "name": f"buffer-{backend}-{os.getpid()}-{time.time_ns()}",
                                    "buffer": {"backend": backend, "url": url}})
    driver_side = shared_buffer(job, job.name)
    name = buffer_options(job.name)["name"] if backend == "memory" else None

    def entry(sample_id, reward):
        return BufferEntry(sample_id, f"response {reward}", [1, 2, 3], reward, 0, 1.0).to_json()

    try:  # delta_hq = 2.05 (navsim); two writers race on "a" and "b"
        first = offer_elsewhere.remote(job.model_dump_json(), name, [entry("a", 2.1), entry("b", 2.3), entry("c", 1.0)])
        second = offer_elsewhere.remote(job.model_dump_json(), name, [entry("a", 2.2), entry("b", 2.2)])
        results = ray.get([first, second])
        assert results[0][2] is False  # below the threshold, whoever asks
        assert ray.get(offer_elsewhere.remote(job.model_dump_json(), name, [entry("d", 2.0), entry("b", 2.2)],
                                              many=True)) == [False, False]  # below delta_hq; not above b's 2.3
        stored = driver_side.get_many(["a", "b", "c"])
        assert {k: e.reward for k, e in stored.items()} == {"a": 2.2, "b": 2.3} and len(driver_side) == 2
        assert driver_side.get("a").text == "response 2.2" and [k for k, _ in driver_side.items()] == ["a", "b"]
        assert not driver_side.offer(BufferEntry.from_json(entry("a", 2.2)))  # equal never replaces
        assert ray.get(offer_elsewhere.remote(job.model_dump_json(), name, [entry("a", 2.25)])) == [True]
        assert driver_side.get("a").reward == 2.25
        batch = [entry("e", 2.06), entry("e", 2.06), entry("c", 1.5), entry("a", 2.3)]
        assert ray.get(offer_elsewhere.remote(job.model_dump_json(), name, batch, many=True)) == [True, False, False, True]
        assert {k: e.reward for k, e in driver_side.items()} == {"a": 2.3, "b": 2.3, "e": 2.06}
        malformed = BufferEntry("", "no sample", [1], 2.5, 0, 1.0)  # the entries before it still go in
        with pytest.raises(ValueError):
            driver_side.offer_many([BufferEntry.from_json(entry("f", 2.1)), malformed,
                                    BufferEntry.from_json(entry("g", 2.1))])
        assert driver_side.get("f").reward == 2.1 and driver_side.get("g") is None
    finally:
        driver_side.clear()
        if backend == "memory":
            ray.kill(driver_side.handle)
        else:
            driver_side.close()


def test_two_actors_match_the_local_worker_shard_by_shard(rollouts, job, policy_dir, tokenizer, samples):
    assert rollouts.generated_tokens() == 0 and rollouts.versions() == [0, 0]  # engines still fresh
    batch = samples[:5]
    started = time.perf_counter()
    groups, stats = rollouts.rollout(batch, 0)
    print(f"first rollout of 5 samples on two actors: {time.perf_counter() - started:.1f} s")
    assert [g.sample_id for g in groups] == [s.sample_id for s in batch]
    assert stats["rollout_shards"] == 2 and stats["actor_retries"] == 0
    assert all(g.branch == "no_cache" and g.members and len(g.members) <= job.group.g for g in groups)
    assert all(m.version == 0 for g in groups for m in g.members)
    # Shard by shard, exactly what one local worker over a fresh engine with the same seed gives.
    (first, tokens_first), (second, tokens_second) = (local_groups(job, policy_dir, tokenizer, batch[:3]),
                                                      local_groups(job, policy_dir, tokenizer, batch[3:]))
    assert signature(groups) == signature(first + second)
    assert max_logprob_gap(groups, first + second) < 1e-5  # fp32 rounding (measured up to 4.8e-7)
    assert rollouts.generated_tokens() == tokens_first + tokens_second > 0


def test_weights_by_reference_advance_versions_and_stale_rollouts_are_refused(rollouts, policy_dir, samples):
    weights = perturbed(policy_dir, seed=1)
    ref = ray.put(weights)
    started = time.perf_counter()
    rollouts.push_weights(ref, 1)
    print(f"weight push by reference to two actors: {1000 * (time.perf_counter() - started):.0f} ms")
    assert rollouts.versions() == [1, 1]
    with pytest.raises(StaleVersionError):
        rollouts.rollout(samples[:2], 0)
    groups, _ = rollouts.rollout(samples[:4], 1)
    assert all(m.version == 1 for g in groups for m in g.members)
    # the actors sample with the pushed weights
    assert engine_gap(policy_dir, weights, groups) < 1e-4 < engine_gap(policy_dir, {}, groups)
    rollouts.push_weights(perturbed(policy_dir, seed=2), 2)  # a plain dict is put once by the backend
    assert rollouts.versions() == [2, 2]


def test_actors_share_the_memory_buffer(rollouts, tokenizer, samples, job):
    from driving.teacher import teacher_response

    chosen = [samples[0], samples[3]]  # one in each actor's shard
    for s in chosen:
        entry = teacher_entry(s, tokenizer, job)
        assert entry.reward >= HQ_THRESHOLD[job.benchmark] and rollouts.buffer.offer(entry)
    groups, _ = rollouts.rollout(samples[:4], 2)
    by_id = {g.sample_id: g for g in groups}
    for s in chosen:
        group = by_id[s.sample_id]
        assert group.branch == "cache" and group.members[0].source == "cache"
        assert group.members[0].text == teacher_response(s)
    assert [by_id[s.sample_id].branch for s in samples[:4] if s not in chosen] == ["no_cache", "no_cache"]
    assert rollouts.buffer_size() == 2 + sum(g.buffer_event == "stored" for g in groups)


def test_dead_actors_are_restarted_and_their_shards_retried_and_drawn_the_same(rollouts, samples, tokenizer, job):
    # Seeded per shard (shard_seed): the same shards at the same version, once more on used actors
    # and once on actors that died (0 re-created with a fresh engine, 1 killed mid-shard and
    # restarted), draw exactly what they drew the first time; unseeded, each call would continue its
    # actor's random stream. Same buffer state each time: one teacher entry in each actor's shard,
    # so both branches are retried (a retried shard reads the snapshot its call took before any
    # shard started).
    assert shard_seed(7, 2, ["a", "b"]) == shard_seed(7, 2, ["a", "b"]) != shard_seed(7, 3, ["a", "b"])
    assert shard_seed(7, 2, ["a", "b"]) != shard_seed(7, 2, ["a", "c"])  # and of which samples the shard holds

    def reset_buffer():
        rollouts.buffer.clear()
        for s in (samples[0], samples[3]):  # shards of 6 samples on two actors: [0, 3) and [3, 6)
            assert rollouts.buffer.offer(teacher_entry(s, tokenizer, job))

    draws = []
    for _ in range(2):
        reset_buffer()
        groups, stats = rollouts.rollout(samples, 2)
        assert stats["actor_retries"] == 0
        draws.append(signature(groups))
    pids, ids = rollouts.pids(), list(rollouts.actor_ids)
    ray.kill(rollouts.actors[0])  # dead for good (no_restart): must be re-created under its name
    crash = KillWhenBusy(pids[1], timeout_s=60.0)  # crashes mid-iteration: Ray restarts it
    reset_buffer()
    crash.start()
    started = time.perf_counter()
    groups, stats = rollouts.rollout(samples, 2)
    returned_at = time.monotonic()
    print(f"rollout with two actor recoveries: {time.perf_counter() - started:.1f} s, stats {stats}")
    crash.join()
    assert crash.killed_at is not None and crash.killed_at < returned_at
    assert [g.sample_id for g in groups] == [s.sample_id for s in samples]
    assert stats["actor_retries"] == 2 and stats["actor_restarts_total"] == 2
    assert all(m.version == 2 for g in groups for m in g.members)  # both got the current weights again
    assert rollouts.versions() == [2, 2]
    new_pids = rollouts.pids()
    assert new_pids[0] != pids[0] and new_pids[1] != pids[1]
    assert rollouts.actor_ids[0] != ids[0] and rollouts.actor_ids[1] == ids[1]  # re-created vs restarted
    assert ray.get(ray.get_actor("raytest-rollout-0").ready.remote())["actor_id"] == rollouts.actor_ids[0]
    draws.append(signature(groups))
    assert [g[1] for g in draws[0]] == ["cache", "no_cache", "no_cache"] * 2
    assert draws[0] == draws[1] == draws[2]
    assert len({m[1] for g in draws[0] for m in g[4]}) > 1  # the texts differ: sampled, not greedy


def test_an_actor_that_does_not_come_back_within_the_recovery_timeout_fails_the_rollout(local_ray, job):
    """`_recover` waited for the dead actor's `ready` without a limit: a restart the cluster had no
    room for (its node gone) kept the job running for good, where a cancel between iterations never
    came. It waits `ray.recovery_timeout_s` now, then fails the job naming the actor (found by
    review). A real actor whose `ready` does not answer in time stands in for the pending restart."""
    from ray.exceptions import RayActorError

    from services.ray_backend import RolloutActorLost

    @ray.remote(num_cpus=0)
    class Pending:
        def ready(self):
            time.sleep(20)

    pool = RayRollouts.__new__(RayRollouts)
    pool.job = job.model_copy(update={"ray": job.ray.model_copy(update={"recovery_timeout_s": 1})})
    pool.prefix, pool._recoveries, pool._weights = "stuck", [0], None
    pool.actors, pool.actor_ids = [Pending.remote()], ["x"]
    started = time.monotonic()
    try:
        with pytest.raises(RolloutActorLost, match=r"stuck-rollout-0 died and was not back within "
                                                   r"ray.recovery_timeout_s=1 s"):
            pool._recover(0, RayActorError())
        assert time.monotonic() - started < 15
    finally:
        ray.kill(pool.actors[0])


def test_an_actor_restarted_while_idle_samples_with_the_pushed_weights(rollouts, samples, tokenizer, job):
    """Only a call that failed made the backend resend the weights: an actor that died after its
    weight load returned (during the checkpoint, say) came back from Ray's restart with the base
    weights, and the next rollout failed the job with StaleVersionError, restarts unused. Each
    rollout call now carries the reference to its version's weights; here the restarted actor draws
    exactly what it drew before it died."""
    def draw():
        rollouts.buffer.clear()
        for s in (samples[0], samples[3]):
            assert rollouts.buffer.offer(teacher_entry(s, tokenizer, job))
        return rollouts.rollout(samples, 2)

    before, _ = draw()
    pid = rollouts.pids()[1]
    os.kill(pid, signal.SIGKILL)  # idle: no call of the backend's sees it die
    deadline = time.monotonic() + 240  # a restart starts vLLM anew: a minute and more beside another test
    while True:
        try:
            info = ray.get(rollouts.actors[1].ready.options(max_task_retries=-1).remote(), timeout=180)
        except ray.exceptions.RayActorError:
            info = None
        if info is not None and info["pid"] != pid:
            break
        assert time.monotonic() < deadline, "Ray did not restart the actor"
        time.sleep(0.2)
    assert info["version"] == 0 and rollouts.versions() == [2, 0]  # back with the base weights
    after, stats = draw()
    assert stats["actor_retries"] == 0 and rollouts.versions() == [2, 2]
    assert all(m.version == 2 for g in after for m in g.members)
    assert signature(after) == signature(before)


def test_the_loop_runs_unchanged_over_ray_actors(rollouts, local_ray, job, policy_dir, tokenizer, samples):
    import json

    from qsgrpo.checkpoint import latest_checkpoint
    from qsgrpo.loop import train

    # This random policy's own responses all score 0 (every advantage 0: an update would leave the
    # weights as they are), so the buffer gets the teacher's responses, tau* of the cache branch,
    # and the lr is raised: the update moves the weights, and "the actors sample with the learner's
    # new weights" is checked against weights that differ from the old ones.
    trained = job.model_copy(update={"optim": job.optim.model_copy(update={"lr": 1e-3})})
    learner = RayLearner(trained, policy_dir)
    rollouts.push_weights(learner.export_weights(), learner.version)  # engines back on pi_0, by reference
    assert rollouts.versions() == [0, 0]
    rollouts.buffer.clear()
    for s in samples:
        rollouts.buffer.offer(teacher_entry(s, tokenizer, job))
    assert len(rollouts.buffer) > 0
    result = train(trained, rollouts, learner, samples, tokenizer)
    assert result == {"state": "succeeded", "step": 1}
    assert learner.version == 1 and rollouts.versions() == [1, 1]
    weights = from_wire(ray.get(learner.export_weights()))
    groups, _ = rollouts.rollout(samples[:2], 1)  # the actors sample with the learner's new weights
    assert engine_gap(policy_dir, weights, groups) < 1e-4 < engine_gap(policy_dir, {}, groups)
    row = json.loads((Path(job.out_dir) / "metrics.jsonl").read_text().splitlines()[-1])
    assert row["groups"] == job.data.samples_per_iteration and row["actor_retries"] == 0
    assert row["steps_taken"] == 1 and row["tokens_generated"] > 0 and row["buffer_hits"] > 0
    assert latest_checkpoint(job.out_dir) is not None
    learner.close()


class RecordingRollouts:
    """Stands in for RayRollouts in `build_backend` (the learner is what is tested): records whether
    the job's learner actor is registered when the rollout actors would be started."""

    seen: list[bool] = []

    def __init__(self, job, model_dir, placement=None):
        RecordingRollouts.seen.append(registered(f"{job.name}-learner"))


def registered(name: str) -> bool:
    try:
        ray.get_actor(name)
        return True
    except ValueError:
        return False


def test_two_learner_ranks_run_the_loop_and_train_as_one_learner(rollouts, local_ray, job, policy_dir, tokenizer,
                                                                 samples, tmp_path):
    """ray.learner_workers = 2: two learner actors in one gloo group (learner.sharded) run the loop
    over the rollout actors (the weights they push are rank 0's gather, the checkpoint a whole
    one-process state), and a further update of theirs equals a one-process learner's resumed from
    that checkpoint (tests/learner/test_sharded.py has the finer cases); a rank's error, and a
    killed rank, fail the next call at once."""
    import json

    from learner.learner import TrainGroup
    from qsgrpo.checkpoint import latest_checkpoint, load_checkpoint
    from qsgrpo.local import build_learner
    from qsgrpo.loop import train

    trained = job.model_copy(update={"out_dir": str(tmp_path), "optim": job.optim.model_copy(update={"lr": 1e-3})})
    sharded = trained.model_copy(update={"ray": job.ray.model_copy(update={"backend": "ray", "learner_workers": 2})})
    learner = RayLearner(sharded, policy_dir)
    try:
        assert [ray.get_actor(f"{job.name}-learner{suffix}") for suffix in ("", "-1")]
        rollouts.push_weights(learner.export_weights(), learner.version)
        rollouts.buffer.clear()
        for s in samples:  # the teacher's responses: advantages that move the weights (as above)
            rollouts.buffer.offer(teacher_entry(s, tokenizer, job))
        assert train(sharded, rollouts, learner, samples, tokenizer) == {"state": "succeeded", "step": 1}
        assert learner.version == 1 and rollouts.versions() == [1, 1]
        row = json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[-1])
        assert row["steps_taken"] == 1 and row["groups"] == job.data.samples_per_iteration
        pushed = from_wire(ray.get(learner.export_weights()))
        assert engine_gap(policy_dir, pushed, rollouts.rollout(samples[:2], 1)[0]) < 1e-4

        local = build_learner(trained, policy_dir)  # one process, resumed from the group's checkpoint
        load_checkpoint(latest_checkpoint(tmp_path), local)
        assert local.version == 1 and local.step == 1
        assert all(torch.equal(pushed[name], value) for name, value in local.export_weights().items())
        gen = torch.Generator().manual_seed(0)
        ids = lambda n: torch.randint(8, 500, (n,), generator=gen).tolist()
        groups = [TrainGroup(ids(12), [ids(5), ids(9), ids(3)], [0.1, 1.4, 0.6], 1) for _ in range(3)]
        got = learner.update(groups, None, learner.ref_logprobs(groups))
        want = local.update(groups, None, local.ref_logprobs(groups))
        for key in ("loss", "grad_norm", "kl_mean", "ratio_mean", "tokens", "groups", "step", "version"):
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-6), key
        after = from_wire(ray.get(learner.export_weights()))
        assert all(torch.allclose(after[name], value, atol=1e-5) for name, value in local.export_weights().items())

        with pytest.raises(ValueError, match="2 learner ranks, but 2 old and 1 ref entries"):
            learner.update(groups, [None, None], learner.ref_logprobs(groups)[:1])  # one entry per rank

        # a rank whose share fails before its pass (frames for a text policy) is raised at once, while
        # rank 0 waits in its first all-gather for a peer that will not come
        from ray.exceptions import RayActorError, RayTaskError

        framed = groups[:2] + [TrainGroup(ids(12), [ids(5)], [0.0], 1, ("frame.png",))]
        started = time.monotonic()
        with pytest.raises(RayTaskError, match="the policy is text-only"):
            learner.ref_logprobs(framed)
        assert time.monotonic() - started < 30
        # a dead rank fails the next call at once: rank 0's collective sees its peer's socket close
        # (gloo), so nothing waits for the group's 600 s timeout
        ray.kill(learner.actors[1])
        started = time.monotonic()
        with pytest.raises(RayActorError):
            learner.update(groups, None, learner.ref_logprobs(groups))
        assert time.monotonic() - started < 30
    finally:
        learner.close()


def test_a_job_learner_starts_before_its_rollout_actors_and_its_failure_is_raised(local_ray, job, tmp_path,
                                                                                   monkeypatch):
    """The learner actor is submitted before the rollout actors are started (so both start at once)
    and awaited before `build_backend` returns: a constructor that fails (here: no model at the
    path) fails the job's start with the actor's error. One learner start; it fails early."""
    import services.ray_backend
    from ray.exceptions import RayActorError

    from qsgrpo.run import build_backend

    monkeypatch.setattr(services.ray_backend, "RayRollouts", RecordingRollouts)
    monkeypatch.setattr(RecordingRollouts, "seen", [])
    # one rollout actor: its placement group (learner 0.5 + 0.5 CPU) fits beside the module's pool (1 CPU)
    named = job.model_copy(update={"name": f"overlap-{time.time_ns()}",
                                   "ray": job.ray.model_copy(update={"backend": "ray", "rollout_actors": 1,
                                                                     "placement_timeout_s": 30})})
    with pytest.raises(RayActorError, match="no-model"):
        build_backend(named, tmp_path / "no-model", None, None)
    assert RecordingRollouts.seen == [True]
