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
    # and so are other engine settings that change greedy responses (found by review: a job whose
    # max_model_len cut responses short chose the hard set of every later job on the policy)
    assert driver_needs_engine(job(**{"engine.max_model_len": 300}), tmp_path)
    assert driver_needs_engine(job(**{"engine.dtype": "bfloat16"}), tmp_path)
    assert not driver_needs_engine(job(**{"engine.cpu_threads": 1, "search.k": 3}), tmp_path)  # these do not
    assert not driver_needs_engine(job(**{"data.hard_split": str(tmp_path / "hard.jsonl")}), None)


def test_evaluate_on_an_own_policy_starts_no_engine_and_evaluates_nothing(tmp_path):
    """A `policy.model_path` job has no held-out split (data_dir None): its `evaluate` runs nothing,
    so a Ray driver starts no engine for it (before, it started one and loaded the final weights
    into it for an evaluation that returned {}). `prepare_job` logs a warning instead."""
    from qsgrpo.run import evaluate_sets, evaluates

    own = job(evaluate=True, **{"policy.model_path": str(tmp_path / "sft"), "data.hard_split": str(tmp_path / "h.jsonl")})
    assert not evaluates(own, None) and not driver_needs_engine(own, None)
    assert evaluate_sets(own, None, None, None, "before") == {}
    assert not evaluates(job(evaluate=True, eval_samples=0), tmp_path)
    assert evaluates(job(evaluate=True), tmp_path) and not evaluates(job(), tmp_path)


def test_the_selection_path_is_the_one_hard_samples_reads(tmp_path):
    from driving.datasets import write_jsonl
    from driving.scenes import generate_samples

    samples = generate_samples(2, seed=3, split="train")
    write_jsonl(selection_path(job(), tmp_path), samples)
    assert [s.sample_id for s in hard_samples(job(), None, None, tmp_path)] == [s.sample_id for s in samples]
    with pytest.raises(RuntimeError, match="needs an engine"):
        hard_samples(job(**{"data.selection_samples": 17}), None, None, tmp_path)


def test_a_run_keeps_its_selection_and_its_resume_trains_on_that_copy(tmp_path):
    """The shared selection cache is keyed by the rule and the engine settings (selection_path); a
    resume whose cache file is gone (removed, or made under an older file name, 168cbe3) selected
    again. A run now keeps the samples it selected in its out_dir (HARD_TRAIN) and a resume reads them
    there: without an engine, whatever the cache holds now. A job on its own split keeps a copy too,
    which its resume checks the split against (test_cli_config.py)."""
    from driving.datasets import write_jsonl
    from driving.scenes import generate_samples
    from qsgrpo.run import HARD_TRAIN

    data, run_dir = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    run_dir.mkdir()
    samples = generate_samples(3, seed=3, split="train")
    write_jsonl(selection_path(job(), data), samples)
    ids = [s.sample_id for s in samples]
    assert [s.sample_id for s in hard_samples(job(), None, None, data, run_dir)] == ids
    assert (run_dir / HARD_TRAIN).read_bytes() == selection_path(job(), data).read_bytes()

    selection_path(job(), data).unlink()  # the cache is gone: the run's own copy stands
    assert not driver_needs_engine(job(), data, run_dir) and driver_needs_engine(job(), data)
    assert [s.sample_id for s in hard_samples(job(), None, None, data, run_dir)] == ids
    write_jsonl(selection_path(job(), data), samples[:1])  # a later selection in the cache: still the copy
    assert [s.sample_id for s in hard_samples(job(), None, None, data, run_dir)] == ids
    assert [s.sample_id for s in hard_samples(job(**{"data.max_hard_samples": 2}), None, None, data, run_dir)] == ids[:2]

    own = tmp_path / "own.jsonl"
    write_jsonl(own, samples[1:])
    other_run = tmp_path / "other"
    other_run.mkdir()
    assert len(hard_samples(job(**{"data.hard_split": str(own)}), None, None, None, other_run)) == 2
    assert (other_run / HARD_TRAIN).read_bytes() == own.read_bytes()


def test_a_fresh_start_drops_the_previous_runs_selection(tmp_path, monkeypatch):
    """A run started afresh in an out_dir (not a resume) selects anew: the copy is a resume's only."""
    import qsgrpo.run as run
    from tests.qsgrpo.test_checkpoint_buffer import stand_in_training

    seen: list[bool] = []
    stand_in_training(monkeypatch)
    prepare = run.prepare_job
    monkeypatch.setattr(run, "prepare_job", lambda job, progress=False, run_dir=None: (
        seen.append((run_dir / run.HARD_TRAIN).exists()), prepare(job, progress, run_dir))[1])
    base = {"out_dir": str(tmp_path / "run"), "evaluate": False, "buffer.backend": "memory", "ray.backend": "local"}
    run.run_training(job(**base))
    (tmp_path / "run" / run.HARD_TRAIN).write_text("")
    run.run_training(job(**base), resume=True)
    run.run_training(job(**base))
    assert seen == [False, True, False]


def test_jobs_starting_at_once_select_once_and_read_one_selection(tmp_path, monkeypatch):
    """Two jobs (threads here; flock locks separate opens, so threads contend as processes do) find
    no selection and select at once. Only one runs the greedy evaluation; the other waits and reads
    what it wrote. (Without the lock both ran it, and both wrote one temporary file: one job's
    replace could find it gone.) The evaluation is a stand-in that takes its time: hardness is not
    what this test is about."""
    import threading
    import time

    import policy.evaluate
    from driving.datasets import write_jsonl
    from driving.scenes import generate_samples

    pool = generate_samples(6, seed=3, split="train")
    write_jsonl(tmp_path / "train.jsonl", pool)
    calls: list[int] = []

    def slow_greedy(engine, tokenizer, samples, benchmark):
        calls.append(len(samples))
        time.sleep(1.0)
        return {}, [{"sample_id": s.sample_id, "valid": i % 2 == 0, "pdms": 1.0} for i, s in enumerate(samples)]

    monkeypatch.setattr(policy.evaluate, "evaluate_samples", slow_greedy)
    picked: dict[int, list[str]] = {}
    errors: list[BaseException] = []

    def start(index: int) -> None:
        try:
            picked[index] = [s.sample_id for s in hard_samples(job(**{"data.selection_samples": 6}), object(),
                                                               None, tmp_path)]
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=start, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert errors == [] and calls == [6]
    assert picked[0] == picked[1] == [s.sample_id for i, s in enumerate(pool) if i % 2 == 1]  # the invalid ones


def test_a_hard_set_that_repeats_a_sample_id_is_refused(tmp_path):
    """One id keys one buffer entry and one group per iteration: two copies in one batch made the
    buffer refuse the second copy's equal tau*, which the group then counted as a second write
    (found by review). The set is refused when loaded, naming the field."""
    from driving.datasets import write_jsonl
    from driving.scenes import generate_samples
    from qsgrpo.config import ConfigRefused

    samples = generate_samples(2, seed=3, split="train")
    split = tmp_path / "hard.jsonl"
    write_jsonl(split, [samples[0], samples[1], samples[0]])
    with pytest.raises(ConfigRefused, match=f"data.hard_split: sample id '{samples[0].sample_id}' appears more"):
        hard_samples(job(**{"data.hard_split": str(split)}), None, None, None)
    assert len(hard_samples(job(**{"data.hard_split": str(split), "data.max_hard_samples": 2}), None, None, None)) == 2
