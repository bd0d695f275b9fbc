"""A Ray job (rollout actors, learner actor) stopped, its processes gone, resumed from its checkpoint,
with a rollout actor killed mid-iteration after the resume, ends with exactly the weights of the
same job run straight through (issue 7 items 2 and 3, on the Ray backend). Marked `slow`: three
`qsgrpo.run.run_training` calls with `ray.backend = "ray"` on a local Ray cluster, each with two
rollout actors (real vLLM engines on the tiny toy policy), a learner actor and a real Redis buffer.

Runs (the same config and seed; delta_hq lowered to 0.2 so that the tiny toy writes buffer entries
and later iterations take the cache branch, SPEC 4):
- straight: iterations 1..4 with no fault.
- interrupted: stopped cooperatively after the step-2 checkpoint (`should_stop`), then every actor
  of the job is killed (what the death of a job's driver does to its non-detached actors); a second
  `run_training(..., resume=True)` restores the learner actor from the checkpoint, pushes its
  weights to two fresh rollout actors and runs iterations 3 and 4; during iteration 3's rollout
  rollout actor 1 is SIGKILLed once busy (Ray restarts it, its shard is retried), and iteration 4
  runs on the restarted actor.
Checked: the same reward means per iteration, and the checkpoint weights at step 2 and the final
weights equal to the straight run's, tensor for tensor (so no sample of the retried shard was
dropped or drawn differently); the training moved them (not a no-op update: max |change| from the
SFT policy above 1e-4 at both steps); the buffer held entries at the stop, still holds them (same
or better) at the end, and the resumed iterations read them (buffer hits); the metrics series is
1..4 once each, one group per sample of every mini-batch, one policy version per iteration, and
counts one actor retry, in iteration 3, and one restart from then on; the killed actor came back as
a new process that holds the current weights, the other kept its process. Placement: every run's
rollout actors run in its one placement group (`services.ray_backend.JobPlacement`), the restarted
actor in it too, and the group is removed when the run returns.
Measured: without the per-shard seeds (`shard_seed`) the reward means already differ in
iteration 3, the first after the resume.
Why it holds: the mini-batch of an iteration depends on (seed, iteration) (qsgrpo.loop.minibatch),
each shard's sampling on (seed, version, sample ids) (services.ray_backend.shard_seed), the buffer
is read once per iteration before any shard starts, and the learner's state comes back from the
checkpoint; nothing depends on which process ran what before.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
import redis
from safetensors.torch import load_file

from bench.bench_e2e import read_metrics
from tests.killers import KillWhenBusy
from tests.reliability.helpers import policy_weights
from tests.services.test_ray_placement import state_of

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]
ITERATIONS, STOP_AFTER = 4, 2
KILL_IN = STOP_AFTER + 1  # the resumed run's first iteration, before which arm_kill arms
ACTORS = 2


def job_config(name: str, out_dir: Path, cache_dir: Path, redis_url: str):
    from qsgrpo.config import JobConfig

    return JobConfig.model_validate({
        "name": name, "seed": 11, "iterations": ITERATIONS, "checkpoint_every": 1, "evaluate": False,
        "out_dir": str(out_dir), "policy": {"preset": "tiny", "cache_dir": str(cache_dir)},
        "buffer": {"backend": "redis", "url": redis_url, "hq_threshold": 0.2},
        "data": {"samples_per_iteration": 4, "selection_samples": 24, "max_hard_samples": 8},
        "search": {"k": 2, "b": 2, "d": 2}, "group": {"g": 3, "topup_rounds": 1},
        "engine": {"kv_cache_gib": 0.125}, "optim": {"lr": 1e-3},
        "ray": {"backend": "ray", "rollout_actors": ACTORS, "cpus_per_actor": 0.5, "learner_cpus": 0.5,
                "max_actor_restarts": 3}})


def kill_job_actors(name: str, timeout_s: float = 60.0) -> None:
    """What a job driver's death does: every actor it owns (rollout, learner) dies with it. (Once
    `run_training` has returned, its handles are gone and Ray may already be reaping them.) Returns
    when none of the names can be looked up any more, so the next run can take them."""
    import ray

    names = [f"{name}-rollout-{i}" for i in range(ACTORS)] + [f"{name}-learner"]
    deadline = time.monotonic() + timeout_s
    while names:
        assert time.monotonic() < deadline, f"actors still registered: {names}"
        for n in list(names):
            try:
                ray.kill(ray.get_actor(n))
            except ValueError:  # not registered (any more)
                names.remove(n)
        time.sleep(0.1)


def groups_of(name: str) -> tuple[str, list]:
    """The job's live placement group id and the group id each of its rollout actors runs in."""
    import ray
    from ray.util import placement_group_table

    live = [i for i, g in placement_group_table().items() if g["name"] == f"{name}-placement" and g["state"] == "CREATED"]
    assert len(live) == 1, placement_group_table()
    return live[0], [ray.get(ray.get_actor(f"{name}-rollout-{i}").ready.remote())["placement_group"]
                     for i in range(ACTORS)]


def max_gap(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max((a[k].float() - b[k].float()).abs().max().item() for k in a)


def test_a_stopped_ray_job_resumes_to_the_uninterrupted_weights(local_ray, toy_cache, redis_server, tmp_path,
                                                                  figures):
    import ray

    from qsgrpo.local import buffer_namespace
    from qsgrpo.run import run_training

    cache = tmp_path / "toy"
    shutil.copytree(toy_cache, cache)
    straight = job_config("resume-straight", tmp_path / "straight", cache, redis_server)
    placed: list[tuple[str, list]] = []  # (the job's placement group id, its rollout actors' group ids)
    summary = run_training(straight, on_iteration=lambda step, metrics: placed.append(groups_of(straight.name)))
    assert summary["state"] == "succeeded" and summary["step"] == ITERATIONS
    assert all(actors == [group] * ACTORS for group, actors in placed) and len({g for g, _ in placed}) == 1
    assert state_of(f"{straight.name}-placement") == ["REMOVED"]  # the run's end released it (and its actors)
    kill_job_actors(straight.name)

    job = job_config("resume-stopped", tmp_path / "stopped", cache, redis_server)
    store, key = redis.Redis.from_url(redis_server), f"qsgrpo:hq:{buffer_namespace(job)}"
    done: list[int] = []
    first = run_training(job, on_iteration=lambda step, metrics: done.append(step),
                         should_stop=lambda: len(done) >= STOP_AFTER)
    assert first["state"] == "cancelled" and first["step"] == STOP_AFTER
    kill_job_actors(job.name)
    snapshot = store.hgetall(key)

    crashes: list[KillWhenBusy] = []
    before: list[dict] = []  # each rollout actor's ready() right before the kill was armed
    identities: dict[int, list[dict]] = {}  # step -> each rollout actor's ready() after that iteration
    ended_at: dict[int, float] = {}  # step -> when its iteration ended (its weights pushed)

    def ready_of_actors() -> list[dict]:
        return [ray.get(ray.get_actor(f"{job.name}-rollout-{i}").ready.remote()) for i in range(ACTORS)]

    def look(step: int, metrics: dict) -> None:
        ended_at[step] = time.monotonic()
        identities[step] = ready_of_actors()
        if step == KILL_IN:
            after_kill.append(groups_of(job.name))

    def arm_kill() -> bool:
        """`should_stop`, which the loop asks right before each iteration's rollout (after the last
        one's checkpoint): before the resumed run's first, iteration KILL_IN, it sets the thread on
        rollout actor 1."""
        if not crashes:
            before.extend(ready_of_actors())
            crashes.append(KillWhenBusy(before[1]["pid"]))
            crashes[0].start()
        return False

    after_kill: list[tuple[str, list]] = []
    second = run_training(job, resume=True, on_iteration=look, should_stop=arm_kill)
    group, actors = after_kill[0]
    assert actors == [group] * ACTORS  # the restarted actor went back into its bundle
    kill_job_actors(job.name)
    assert second["state"] == "succeeded" and second["step"] == ITERATIONS and second["resumed_from"] == STOP_AFTER
    assert len(crashes) == 1
    crashes[0].join(timeout=10)
    killed_at = crashes[0].killed_at
    assert killed_at is not None and killed_at < ended_at[KILL_IN]  # in iteration KILL_IN (armed just before it)
    assert [a["version"] for a in before] == [STOP_AFTER] * ACTORS  # the fresh actors got the checkpoint's weights
    last = identities[ITERATIONS]
    assert last[0]["pid"] == before[0]["pid"] and last[1]["pid"] != before[1]["pid"]  # only the killed one is new
    assert [a["version"] for a in last] == [ITERATIONS] * ACTORS  # the restarted actor holds the current weights

    series = read_metrics(job.out_dir)
    steps = range(1, ITERATIONS + 1)
    assert [r["step"] for r in series] == list(steps) and [r["version"] for r in series] == list(steps)
    assert [r["groups"] for r in series] == [job.data.samples_per_iteration] * ITERATIONS  # no sample dropped
    assert [r["actor_retries"] for r in series] == [int(s == KILL_IN) for s in steps]
    assert [r["actor_restarts_total"] for r in series] == [int(s >= KILL_IN) for s in steps]  # per run: fresh at 3
    straight_series = read_metrics(straight.out_dir)
    assert [r["reward_mean"] for r in series] == [r["reward_mean"] for r in straight_series]
    assert sum(r["buffer_hits"] for r in series[STOP_AFTER:]) > 0  # the resumed run used the kept entries

    after = store.hgetall(key)
    assert snapshot, "no buffer entry at the stop: lower delta_hq or add samples"
    for sample_id, raw in snapshot.items():
        assert sample_id in after and (after[sample_id] == raw or
                                       json.loads(after[sample_id])["reward"] > json.loads(raw)["reward"])

    at_stop, final = policy_weights(straight.out_dir, STOP_AFTER), policy_weights(straight.out_dir, ITERATIONS)
    sft = load_file(cache / "tiny" / "model" / "model.safetensors")
    moved = [max_gap({k: sft[k] for k in w}, w) for w in (at_stop, final)]
    assert min(moved) > 1e-4, f"the updates left the weights at the SFT policy (max change {moved})"
    assert max_gap(policy_weights(job.out_dir, STOP_AFTER), at_stop) == 0.0
    assert max_gap(policy_weights(job.out_dir, ITERATIONS), final) == 0.0
    figures.update(job_stops_resumed=1, actor_deaths_survived=1, resumed_from_step=STOP_AFTER, iterations=ITERATIONS,
                   actor_retries=[r["actor_retries"] for r in series], groups_per_iteration=[r["groups"] for r in series],
                   buffer_entries_at_stop=len(snapshot), buffer_entries_after=len(after),
                   max_weight_change_from_sft=moved[1], final_weights_equal_uninterrupted=True)
