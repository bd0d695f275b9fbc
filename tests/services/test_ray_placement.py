"""A Ray job's learner and rollout actors are gang-scheduled in one placement group
(`services.ray_backend.JobPlacement`, made by `qsgrpo.run.build_backend`): the cluster reserves
all their resources at once or the job fails after `ray.placement_timeout_s`, naming what it asked
for, with none of its actors started. On a local Ray of 2 CPUs (`local_ray`); no engine starts
here. That the actors of a real job run inside their group, that a restarted actor returns to its
bundle, and that the group goes when the run ends is checked by
tests/reliability/test_ray_resume.py.
"""
from __future__ import annotations

import time

import pytest
import ray
from ray.util import placement_group_table

from qsgrpo.config import JobConfig
from services.ray_backend import JobPlacement, PlacementTimeout


def job(name: str, **ray_section) -> JobConfig:
    """A Ray job; it waits 30 s to be placed, not the default 300 (an empty cluster places one in ms)."""
    return JobConfig.model_validate({"name": name, "ray": {"backend": "ray", "placement_timeout_s": 30, **ray_section}})


def free_cpus(expected: float, timeout_s: float = 10.0) -> float:
    """The cluster's free CPUs once they read `expected` (a removal is released asynchronously)."""
    deadline = time.monotonic() + timeout_s
    while (free := ray.available_resources().get("CPU", 0.0)) != expected and time.monotonic() < deadline:
        time.sleep(0.05)
    return free


def state_of(name: str) -> list[str]:
    return [g["state"] for g in placement_group_table().values() if g["name"] == name]


def test_bundles_follow_the_ray_section_and_an_actor_without_resources_gets_none(local_ray):
    """Learner ranks first (one bundle each), then the rollout actors."""
    placement = JobPlacement(job("shape", rollout_actors=2, cpus_per_actor=0.5, gpus_per_actor=0, learner_cpus=0.25),
                             "shape")
    try:
        assert placement.bundles == [{"CPU": 0.25}, {"CPU": 0.5}, {"CPU": 0.5}] and placement.strategy == "PACK"
        placement.wait()
        assert state_of("shape-placement") == ["CREATED"]
        assert [placement.options(role)["scheduling_strategy"].placement_group_bundle_index for role in range(3)] == [0, 1, 2]
    finally:
        placement.remove()
    assert state_of("shape-placement") == ["REMOVED"]

    bare = JobPlacement(job("bare", rollout_actors=2, cpus_per_actor=0, learner_cpus=1), "bare")
    try:
        assert bare.bundles == [{"CPU": 1.0}]
        assert bare.options(0)["scheduling_strategy"].placement_group_bundle_index == 0
        assert bare.options(1) == bare.options(2) == {}  # placed as before, outside the group
    finally:
        bare.remove()
    ranks = JobPlacement(job("ranks", rollout_actors=1, cpus_per_actor=0.5, learner_cpus=0.25, learner_workers=3),
                         "ranks")  # not waited for: only the roles' order is checked
    try:
        assert ranks.bundles == [{"CPU": 0.25}] * 3 + [{"CPU": 0.5}] and ranks.learners == 3
        assert [ranks.options(role)["scheduling_strategy"].placement_group_bundle_index for role in range(4)] == [0, 1, 2, 3]
    finally:
        ranks.remove()
    nothing = JobPlacement(job("nothing", rollout_actors=1, cpus_per_actor=0, learner_cpus=0), "nothing")
    assert nothing.group is None and nothing.options(0) == {} and nothing.options(1) == {}
    nothing.wait()  # nothing to place: returns at once
    nothing.remove()


def test_a_group_removed_as_soon_as_it_is_made_gives_back_all_it_reserved(local_ray):
    """Ray leaks the bundles of a group removed while they are being reserved (here one such leak of
    1.25 CPUs came in 16-28 create-then-remove cycles, and a later group of 1.5 CPUs then never
    placed: the pattern in which the CI run of 2026-12-24 failed these tests, then hung).
    `remove()` lets a reservation in flight finish first. 100 cycles of the shape that leaked."""
    spec = job("churn", rollout_actors=1, cpus_per_actor=0.5, learner_cpus=0.25, learner_workers=3)
    for cycle in range(100):
        JobPlacement(spec, f"churn-{cycle}").remove()
        assert free_cpus(2.0, timeout_s=5.0) == 2.0, f"cycle {cycle} left {ray.available_resources()}"


def test_a_job_that_does_not_fit_fails_naming_its_bundles_and_starts_no_actor(local_ray, tmp_path):
    from qsgrpo.run import build_backend

    too_big = job("too-big", rollout_actors=3, cpus_per_actor=1, learner_cpus=1, placement_timeout_s=1)
    started = time.monotonic()
    with pytest.raises(PlacementTimeout, match=r"placement_timeout_s=1 s: asked for 4 bundles \[\{'CPU': 1\.0\}") as err:
        build_backend(too_big, tmp_path / "never-loaded", None, None)
    assert time.monotonic() - started < 10
    assert "the cluster has {'CPU': 2.0, 'GPU': 0.0}" in str(err.value)
    with pytest.raises(ValueError):
        ray.get_actor("too-big-learner")
    assert state_of("too-big-placement") == ["REMOVED"]
    assert free_cpus(2.0) == 2.0


def test_a_finished_jobs_actors_outside_its_group_go_too_and_their_names_are_free(local_ray):
    """Removing the group killed only the actors in it: the memory buffer's actor (no bundle) and a
    rollout actor that declares no resources outlived the run, so the job's next run in this process
    (a resume from a notebook) failed on the taken buffer name. Stand-ins under the job's names (no
    engine starts here): `release_backend` kills every actor the job names, then the group."""
    from qsgrpo.run import release_backend
    from services.ray_backend import BufferActor, buffer_options, rollout_options

    @ray.remote(num_cpus=0)
    class StandIn:
        def ready(self) -> bool:
            return True

    spec = job("leftover", rollout_actors=2, cpus_per_actor=0, learner_cpus=0.5)
    placement = JobPlacement(spec, "leftover")
    placement.wait()
    buffer = BufferActor.options(**buffer_options("leftover")).remote("leftover", 0.5)
    bare = StandIn.options(name=rollout_options(spec, "leftover", 1)["name"]).remote()
    placed = StandIn.options(name="leftover-learner", **placement.options(0)).remote()
    assert ray.get([buffer.get_many.remote([]), bare.ready.remote(), placed.ready.remote()]) == [{}, True, True]
    release_backend(spec, placement)
    for name in ("leftover-buffer", "leftover-rollout-1", "leftover-learner"):
        with pytest.raises(ValueError):
            ray.get_actor(name)
    assert state_of("leftover-placement") == ["REMOVED"]
    again = BufferActor.options(**buffer_options("leftover")).remote("leftover", 0.5)  # the next run's
    assert ray.get(again.get_many.remote([])) == {}
    ray.kill(again)


def test_a_second_job_waits_for_all_its_resources_not_for_part_of_them(local_ray):
    """A holds 1.5 of the 2 CPUs. B asks for 1 CPU in two bundles of 0.5: one would fit, but B gets
    none of it (without the group B's learner would have started and held the free 0.5 while its
    rollout actor waited). Once A is gone, B is placed."""
    a = JobPlacement(job("a", rollout_actors=2, cpus_per_actor=0.5, learner_cpus=0.5), "a")
    a.wait()
    try:
        b = JobPlacement(job("b", rollout_actors=1, cpus_per_actor=0.5, learner_cpus=0.5, placement_timeout_s=1), "b")
        with pytest.raises(PlacementTimeout):
            b.wait()
        assert free_cpus(0.5) == 0.5  # B reserved nothing
    finally:
        a.remove()
    b = JobPlacement(job("b", rollout_actors=1, cpus_per_actor=0.5, learner_cpus=0.5, placement_timeout_s=10), "b")
    b.wait()
    assert free_cpus(1.0) == 1.0
    b.remove()
    assert free_cpus(2.0) == 2.0



def test_a_tensor_parallel_engine_in_its_bundle_keeps_vllms_multiprocessing_executor(local_ray, monkeypatch):
    """In any placement group vLLM picks its Ray executor for TP > 1, which needs one GPU per bundle
    and so refuses a rollout actor's bundle of `tensor_parallel_size` GPUs; the engine asks for
    the multiprocessing executor, which runs its TP workers on the actor's own GPUs. vLLM's real
    choice, made here as in a rollout actor: Ray's "current placement group" answers with the job's
    group, as it does inside a bundle (measured in an actor: the same two executors)."""
    import ray.util
    from vllm.config import ParallelConfig

    from actor.vllm_engine import EngineConfig

    assert "distributed_executor_backend" not in EngineConfig().llm_kwargs("unused", multimodal=False)  # TP 1: "uni"
    kwargs = EngineConfig(tensor_parallel_size=2).llm_kwargs("unused", multimodal=False)
    asked = {k: kwargs[k] for k in ("tensor_parallel_size", "distributed_executor_backend")}
    placement = JobPlacement(job("tp", rollout_actors=1, cpus_per_actor=0.5, learner_cpus=0.5), "tp")
    placement.wait()
    try:
        assert ParallelConfig(tensor_parallel_size=2).distributed_executor_backend == "mp"  # outside a group
        monkeypatch.setattr(ray.util, "get_current_placement_group", lambda: placement.group)
        assert ParallelConfig(tensor_parallel_size=2).distributed_executor_backend == "ray"  # left to choose
        assert ParallelConfig(**asked).distributed_executor_backend == "mp"
    finally:
        placement.remove()
