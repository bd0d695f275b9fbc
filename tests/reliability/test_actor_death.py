"""A rollout actor killed mid-iteration during a whole training loop (issue 7 item 3). Marked
`slow`: a local Ray cluster with two rollout actors (real in-process vLLM engines on the tiny toy
policy) and a learner actor.

tests/services/test_ray_backend.py already kills actors around one `RayRollouts.rollout` call;
this test goes through a whole job's controller instead: `qsgrpo.loop.train` over three
iterations on `RayRollouts` and `RayLearner`. During iteration 2 a thread SIGKILLs rollout actor 1
once its process has burnt 50 ms of CPU in that iteration (it is mid-rollout). Checked:
- the job completes every iteration (`succeeded`, step 3, one policy version per iteration);
- no sample of the shard is dropped: each iteration returns one group per requested sample, in
  order, and the metrics count exactly that many groups;
- the metrics series counts the retry: `actor_retries` is [0, 1, 0] and `actor_restarts_total`
  [0, 1, 1]; the killed actor came back as a new process holding the current weights.
"""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from tests.killers import KillWhenBusy

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


class Recording:
    """The `Rollouts` of the loop, recording each call's samples and groups; kills during call `kill_on`."""

    def __init__(self, inner, kill_on: int, victim: int):
        self.inner, self.kill_on, self.victim = inner, kill_on, victim
        self.calls: list[tuple[list[str], list[str], float]] = []
        self.crash: KillWhenBusy | None = None

    def rollout(self, samples, version):
        if len(self.calls) + 1 == self.kill_on:
            self.crash = KillWhenBusy(self.inner.pids()[self.victim])
            self.crash.start()
        groups, stats = self.inner.rollout(samples, version)
        self.calls.append(([s.sample_id for s in samples], [g.sample_id for g in groups], time.monotonic()))
        return groups, stats

    def push_weights(self, weights, version):
        self.inner.push_weights(weights, version)

    def buffer_size(self):
        return self.inner.buffer_size()

    def generated_tokens(self):
        return self.inner.generated_tokens()


def test_whole_loop_survives_a_rollout_actor_death(local_ray, toy_cache, tmp_path, figures):
    from driving.scenes import generate_samples
    from policy.tokenizer import load_tokenizer
    from qsgrpo.config import JobConfig
    from qsgrpo.loop import train
    from services.ray_backend import RayRollouts
    from services.ray_learner import RayLearner

    model_dir = str(Path(toy_cache) / "tiny" / "model")
    job = JobConfig.model_validate({
        "name": "actordeath", "seed": 5, "iterations": 3, "checkpoint_every": 3, "evaluate": False,
        "out_dir": str(tmp_path / "run"), "data": {"samples_per_iteration": 4},
        "search": {"k": 2, "b": 2, "d": 2, "max_tokens": 48}, "group": {"g": 3, "topup_rounds": 1},
        "engine": {"kv_cache_gib": 0.125}, "optim": {"lr": 1e-3},
        "ray": {"rollout_actors": 2, "cpus_per_actor": 0.5, "learner_cpus": 0.5, "max_actor_restarts": 3}})
    Path(job.out_dir).mkdir(parents=True)
    samples = generate_samples(8, seed=3)
    pool = RayRollouts(job, model_dir)
    learner = RayLearner(job, model_dir)
    rollouts = Recording(pool, kill_on=2, victim=1)
    pids_before = pool.pids()
    series: list[dict] = []
    try:
        result = train(job, rollouts, learner, samples, load_tokenizer(model_dir),
                       on_iteration=lambda step, metrics: series.append(metrics))
        pids_after, versions = pool.pids(), pool.versions()
    finally:
        pool.close()
        learner.close()
    assert result == {"state": "succeeded", "step": 3}
    assert rollouts.crash is not None and rollouts.crash.killed_at is not None
    assert rollouts.crash.killed_at < rollouts.calls[1][2]  # the kill landed inside iteration 2's rollout
    for asked, got, _ in rollouts.calls:
        assert got == asked and len(got) == job.data.samples_per_iteration
    assert [m["groups"] for m in series] == [job.data.samples_per_iteration] * 3
    assert [m["actor_retries"] for m in series] == [0, 1, 0]
    assert [m["actor_restarts_total"] for m in series] == [0, 1, 1]
    assert [m["version"] for m in series] == [1, 2, 3] and versions == [3, 3]
    assert pids_after[0] == pids_before[0] and pids_after[1] != pids_before[1]
    figures.update(actor_deaths_survived=1, iterations=3, actor_retries=[m["actor_retries"] for m in series],
                   groups_per_iteration=[m["groups"] for m in series])
