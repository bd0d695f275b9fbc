"""A job's own process starts an engine only where it uses one (qsgrpo.run.driver_needs_engine):
the local backend's rollouts, evaluation, or a hard-sample selection not yet cached. The Ray runs
of tests/reliability (test_ray_resume.py: its resumed runs find the selection cached) and
tests/services/test_ray_backend.py run the engine-less driver for real."""
from __future__ import annotations

import pytest

from qsgrpo.config import load_config
from qsgrpo.run import driver_needs_engine, hard_samples, selection_path


def job(**overrides):
    return load_config(overrides={"ray.backend": "ray", "evaluate": False, **overrides})


def test_a_ray_driver_needs_an_engine_only_to_evaluate_or_to_select(tmp_path):
    assert driver_needs_engine(job(**{"ray.backend": "local"}), tmp_path)  # it runs the rollouts
    assert driver_needs_engine(job(evaluate=True), tmp_path)
    assert driver_needs_engine(job(), tmp_path)  # nothing selected yet
    selection_path(job(), tmp_path).write_text("")
    assert not driver_needs_engine(job(), tmp_path)
    # another rule is another selection, not yet made
    assert driver_needs_engine(job(**{"data.selection_samples": 17}), tmp_path)
    assert not driver_needs_engine(job(**{"data.hard_split": str(tmp_path / "hard.jsonl")}), None)


def test_the_selection_path_is_the_one_hard_samples_reads(tmp_path):
    from driving.datasets import write_jsonl
    from driving.scenes import generate_samples

    samples = generate_samples(2, seed=3, split="train")
    write_jsonl(selection_path(job(), tmp_path), samples)
    assert [s.sample_id for s in hard_samples(job(), None, None, tmp_path)] == [s.sample_id for s in samples]
    with pytest.raises(RuntimeError, match="needs an engine"):
        hard_samples(job(**{"data.selection_samples": 17}), None, None, tmp_path)
