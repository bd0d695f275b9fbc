"""The job's learner as Ray actors: `RayLearner` gives the controller (qsgrpo.loop.train) and
qsgrpo.checkpoint the learner methods of the one-process backend, over one `LearnerActor` per rank.

Contracts:
- `<prefix>-learner` is rank 0; with `ray.learner_workers` = W > 1 ranks 1.. are
  `<prefix>-learner-<r>`, each in its own bundle of the job's placement group
  (`ray_backend.JobPlacement`, learner ranks first), and they train as one
  `learner.sharded.ShardedLearner` in a torch.distributed group of their own.
- Not restarted (max_restarts=0): the learner's state is only recoverable from a checkpoint, so
  its death (any rank's) fails the job, which resumes from the last checkpoint, with any number of
  ranks (the checkpoint holds the whole, unsharded state in the one-process format).
- The teacher-forced reference log-probs stay in the object store between `ref_logprobs` and
  `update`. The actor trains on the GPUs it declares (`ray.learner_gpus`, `optim.device`) and
  hands out CPU tensors only, so a driver without a GPU can take them: qsgrpo.checkpoint reads
  `learner.state()` and `learner.policy` (CPU copies) into the driver and writes there;
  `RayLearner.save_policy(dir, tokenizer)` writes on rank 0's node instead (shared storage).
- Weights leave as `services.wire.WireWeights` (ray_backend's module docstring: one object-store
  copy per version, handed to every rollout actor by reference).
"""
from __future__ import annotations

from typing import Any

import ray

from qsgrpo.config import JobConfig
from services.ray_backend import JobPlacement, _require_ray
from services.wire import WireWeights, to_wire


def learner_options(job: JobConfig, prefix: str, rank: int = 0) -> dict[str, Any]:
    """Rank 0 is `<prefix>-learner`, rank r > 0 (`ray.learner_workers` > 1) `<prefix>-learner-<r>`."""
    r = job.ray
    return {"name": f"{prefix}-learner" + (f"-{rank}" if rank else ""), "num_cpus": r.learner_cpus,
            "num_gpus": r.learner_gpus, "max_restarts": 0}


# A learner rank that waits this long in a collective (a rank died, or skipped one) fails instead.
LEARNER_GROUP_TIMEOUT_S = 600


@ray.remote
class LearnerActor:
    """One rank of the job's learner in its own Ray worker process, on the device `optim.device`
    picks there (`qsgrpo.local.learner_device`); what it returns is on the CPU.

    With `world` = 1 it holds a `learner.learner.Learner`. With more, rank 0 names a rendezvous
    address (`address`), every rank `join`s the torch.distributed group there (NCCL on GPUs, gloo
    on CPUs) and holds a `learner.sharded.ShardedLearner`; the collectives (the passes, `state`,
    `export_weights`, `policy`, `save_policy`) are called on every rank, in the same order."""

    def __init__(self, job: JobConfig, model_dir: str, rank: int = 0, world: int = 1):
        from qsgrpo.local import apply_cpu_threads
        from qsgrpo.run import seed_everything

        apply_cpu_threads(job)
        seed_everything(job.seed)
        self.job, self.model_dir, self.rank, self.world = job, model_dir, rank, world
        self.learner = self._build() if world == 1 else None

    def _build(self):
        from qsgrpo.local import build_learner

        return build_learner(self.job, self.model_dir, sharded=self.world > 1)

    def address(self) -> str:
        """A TCP rendezvous on this node (rank 0's) for the group's `join`."""
        import socket

        with socket.socket() as s:
            s.bind(("", 0))
            port = s.getsockname()[1]
        return f"tcp://{ray.util.get_node_ip_address()}:{port}"

    def join(self, address: str) -> None:
        """Join the job's learner group at `address`, then build this rank's sharded learner."""
        import datetime

        import torch.distributed as dist

        from qsgrpo.local import learner_device

        backend = "nccl" if learner_device(self.job).type == "cuda" else "gloo"
        dist.init_process_group(backend, init_method=address, rank=self.rank, world_size=self.world,
                                timeout=datetime.timedelta(seconds=LEARNER_GROUP_TIMEOUT_S))
        self.learner = self._build()

    def version(self) -> int:
        return self.learner.version

    def ref_logprobs(self, groups) -> list:
        return [t.cpu() for t in self.learner.ref_logprobs(groups)]  # the object store holds CPU tensors

    def update(self, groups, old: list, ref: list) -> tuple[dict, int]:
        return self.learner.update(groups, old, ref), self.learner.version

    def export_weights(self) -> WireWeights | ray.ObjectRef | None:
        """The wire weights; in a group, rank 0 returns a reference to them (put here, so that the
        driver can wait for every rank's answer without fetching the weights) and the others None."""
        if self.world == 1:  # no snapshot copy needed: the return value is serialised into the object store right here
            from learner.model import state_dict_for_engine

            return to_wire(state_dict_for_engine(self.learner.policy))
        weights = self.learner.export_weights()
        return ray.put(to_wire(weights)) if self.rank == 0 else None

    def state(self) -> dict:
        return self.learner.state()

    def load_state(self, state: dict) -> int:
        self.learner.load_state(state)
        return self.learner.version

    def policy(self):
        return self.learner.cpu_policy()

    def save_policy(self, directory: str, tokenizer) -> None:
        from learner.model import save_policy

        model = self.learner.policy if self.world == 1 else self.learner.cpu_policy()
        if self.rank == 0:
            save_policy(model, tokenizer, directory)


class RayLearner:
    """The learner methods the loop (and qsgrpo.checkpoint) use, over the job's `LearnerActor`s.

    Every call goes to every rank, and their answers are awaited together (`_gather`: the first
    failure is raised at once, not after the other ranks time out in a collective); rank 0's is
    returned. Large values stay in the object store: `ref_logprobs` returns ObjectRefs (once
    computed), one per rank, that `update` passes back to their ranks (the old log-probs come from
    the update's first pass); with several ranks the driver fetches them once, to see an error at
    once (log-probs are small). `export_weights` returns the ObjectRef of rank 0's weights, which
    `RayRollouts.push_weights` hands to every rollout actor; the driver never fetches them (in a
    group, rank 0 answers with a reference it put, so every rank's answer is awaited). `version`
    is cached: it changes only in `update` and `load_state`. `policy` fetches a CPU copy of the
    model (for `qsgrpo.checkpoint`; `save_policy` writes on rank 0's node instead).

    The constructor only submits the actors (and, for several ranks, their rendezvous), so their
    start (imports, model, reference copy) can overlap the rollout actors' (`qsgrpo.run.build_backend`);
    `ready()` waits for them and raises what their start raised. `version` calls `ready()` the
    first time it is read.
    """

    def __init__(self, job: JobConfig, model_dir: str, prefix: str | None = None,
                 placement: JobPlacement | None = None):
        _require_ray()
        world = job.ray.learner_workers
        self.actors = [
            LearnerActor.options(**learner_options(job, prefix or job.name, rank),
                                 **({} if placement is None else placement.options(rank))).remote(
                job, str(model_dir), rank, world)
            for rank in range(world)]
        if world > 1:
            address = self.actors[0].address.remote()  # resolved by Ray before any rank's join runs
            self._joined = [a.join.remote(address) for a in self.actors]
        else:
            self._joined = []
        self._started = [a.version.remote() for a in self.actors]
        self._version: int | None = None

    def ready(self) -> int:
        """Wait until every rank has started; the policy version."""
        if self._version is None:
            _gather(self._joined)
            self._version = _gather(self._started)[0]
        return self._version

    @property
    def version(self) -> int:
        return self.ready()

    def _all(self, method: str, *args) -> list:
        return [getattr(a, method).remote(*args) for a in self.actors]

    def ref_logprobs(self, groups) -> list[ray.ObjectRef]:
        groups = ray.put(list(groups))  # once, for every rank
        refs = self._all("ref_logprobs", groups)
        if len(refs) == 1:
            ray.wait(refs, fetch_local=False)  # computed; an error in it surfaces in `update`
        else:  # a rank that failed leaves the others in a collective: raise at once (fetches the log-probs)
            _gather(refs)
        return refs

    def update(self, groups, old, ref: list[ray.ObjectRef]) -> dict:
        """`ref` as `ref_logprobs` gave it; `old`: None (from the update's first pass, as the loop
        does) or, like `ref`, one entry per rank."""
        groups = ray.put(list(groups))
        olds = [None] * len(self.actors) if old is None else list(old)
        if len(olds) != len(self.actors) or len(ref) != len(self.actors):
            raise ValueError(f"{len(self.actors)} learner ranks, but {len(olds)} old and {len(ref)} ref entries")
        answers = _gather([a.update.remote(groups, o, r) for a, o, r in zip(self.actors, olds, ref)])
        metrics, self._version = answers[0]
        return metrics

    def export_weights(self) -> ray.ObjectRef:
        refs = self._all("export_weights")  # every rank takes part in the gather
        if len(refs) == 1:
            return refs[0]
        return _gather(refs)[0]  # rank 0's reference to the weights (the others answer None), or the first error

    def state(self) -> dict:
        return _gather(self._all("state"))[0]

    def load_state(self, state: dict) -> None:
        self._version = _gather(self._all("load_state", ray.put(state)))[0]

    @property
    def policy(self):
        return _gather(self._all("policy"))[0]

    def save_policy(self, directory, tokenizer) -> None:
        _gather(self._all("save_policy", str(directory), tokenizer))

    def close(self) -> None:
        for actor in self.actors:
            ray.kill(actor)


def _gather(refs: list[ray.ObjectRef]) -> list:
    """The values of `refs`, in order; the first error among them is raised as soon as it exists."""
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        ray.get(done)
    return ray.get(list(refs))
