"""qsgrpo.local's factories: the typed job config mapped onto the learner settings, the buffer and
the process's threads it builds, each field set away from its default so that a dropped or swapped
one shows."""
from __future__ import annotations

import os

import torch

from qsgrpo.config import JobConfig
from qsgrpo.local import apply_cpu_threads, buffer_namespace, learner_settings, make_buffer


def test_every_optimiser_field_reaches_the_learner_settings():
    optim = {"lr": 2e-3, "warmup_ratio": 0.25, "schedule": "cosine", "max_grad_norm": 0.5, "weight_decay": 0.01,
             "updates_per_iteration": 3, "clip_eps": 0.3, "beta": 0.05, "adv_eps": 1e-3, "compute_dtype": "bfloat16"}
    settings = learner_settings(JobConfig.model_validate({"iterations": 7, "optim": optim}))
    assert {name: getattr(settings, name) for name in optim} == optim
    assert settings.total_steps == 7 * 3  # every optimiser step of the run, for the schedule


def test_the_buffer_keeps_the_jobs_delta_hq_and_one_namespace_however_the_out_dir_is_spelled(tmp_path):
    """SPEC 1: delta_hq is 2.05 on NAVSIM's PDMS scale and 1.8 on nuScenes'; `buffer.hq_threshold`
    overrides it. The default namespace digests the resolved out_dir, so a symlink to it is the
    same run's buffer."""
    for benchmark, delta in (("navsim", 2.05), ("nuscenes", 1.8)):
        assert make_buffer(JobConfig.model_validate({"benchmark": benchmark})).threshold == delta
    assert make_buffer(JobConfig.model_validate({"buffer": {"hq_threshold": 0.4}})).threshold == 0.4
    (tmp_path / "run").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "run")
    names = {buffer_namespace(JobConfig.model_validate({"out_dir": str(tmp_path / d)})) for d in ("run", "link")}
    assert len(names) == 1


def test_cpu_threads_sets_openmps_count_too(monkeypatch):
    """For OpenMP runtimes not yet started (a BLAS): OMP_NUM_THREADS follows `engine.cpu_threads`,
    even where torch already runs that many threads."""
    monkeypatch.setenv("OMP_NUM_THREADS", "999")
    n = torch.get_num_threads()
    apply_cpu_threads(JobConfig.model_validate({"engine": {"cpu_threads": n}}))
    assert os.environ["OMP_NUM_THREADS"] == str(n)
