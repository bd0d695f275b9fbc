"""A checkpoint holds an in-process buffer's entries and a resume puts back exactly those
(qsgrpo.checkpoint, qsgrpo.loop.resume_step). The end-to-end check against an uninterrupted run is
tests/e2e/test_train_loop.py::test_a_resumed_memory_buffer_job_redoes_the_uninterrupted_run."""
from __future__ import annotations

import dataclasses
import errno
import logging
import shutil
from pathlib import Path

import pytest

from buffer.base import BufferEntry
from buffer.memory import MemoryBuffer
from qsgrpo.checkpoint import BUFFER_FILE, latest_checkpoint, load_buffer_entries, save_checkpoint
from qsgrpo.config import load_config
from qsgrpo.loop import resume_step
from tests.learner.test_learner import make_learner


class StubTokenizer:  # a checkpoint saves the tokenizer beside the weights; not under test here
    def save_pretrained(self, path):
        Path(path, "tokenizer.json").write_text("{}")


def entry(sample_id: str, reward: float, version: int = 1) -> BufferEntry:
    return BufferEntry(sample_id, f"response of {sample_id}", [3, 4, 5], reward, version, created_at=1.5)


@pytest.fixture
def job(tmp_path):
    return load_config(overrides={"out_dir": str(tmp_path / "run")})


def by_id(buffer) -> dict[str, BufferEntry]:
    return dict(buffer.items())


def test_resume_puts_back_exactly_the_entries_of_the_checkpoint(job):
    saved = [entry("a", 2.2), entry("b", 2.5, version=2)]
    save_checkpoint(job.out_dir, 3, make_learner(), StubTokenizer(), buffer_entries=saved)
    lines = (latest_checkpoint(job.out_dir) / BUFFER_FILE).read_text().splitlines()
    assert [BufferEntry.from_json(line) for line in lines] == saved

    buffer = MemoryBuffer("resume", 2.05)
    buffer.offer(entry("stale", 3.0))  # written after the checkpoint: not part of the state at step 3
    buffer.offer(entry("a", 2.9))  # a better one than the checkpoint's, also from later
    assert resume_step(job, make_learner(), buffer) == 3
    assert by_id(buffer) == {"a": saved[0], "b": saved[1]}


def test_a_checkpoint_write_cut_by_a_crash_is_redone_over_its_leftovers(job):
    """A crash while step 5 was written leaves `.tmp_step_5` (here with a stray file); the resumed
    job writes step 5 again, which must replace the leftovers, not fail on them at every attempt.
    An older complete step_5 is replaced too."""
    root = Path(job.out_dir) / "checkpoints"
    (root / ".tmp_step_5" / "policy").mkdir(parents=True)
    (root / ".tmp_step_5" / "learner.pt").write_bytes(b"cut off")
    (root / "step_5").mkdir()
    (root / "step_5" / "stale").write_text("from an earlier run")
    final = save_checkpoint(job.out_dir, 5, make_learner(), StubTokenizer(), buffer_entries=[entry("a", 2.2)])
    assert final == root / "step_5" and latest_checkpoint(job.out_dir) == final
    assert not (root / ".tmp_step_5").exists() and not (final / "stale").exists()
    assert load_buffer_entries(final) == [entry("a", 2.2)]


def test_an_empty_buffer_is_saved_as_empty_and_a_redis_job_saves_none(job):
    save_checkpoint(job.out_dir, 1, make_learner(), StubTokenizer(), buffer_entries=[])
    assert load_buffer_entries(latest_checkpoint(job.out_dir)) == []
    save_checkpoint(job.out_dir, 2, make_learner(), StubTokenizer())  # no snapshot: a Redis buffer keeps its own
    assert load_buffer_entries(latest_checkpoint(job.out_dir)) is None


def test_a_checkpoint_without_entries_empties_the_buffer_and_says_so(job, caplog):
    save_checkpoint(job.out_dir, 2, make_learner(), StubTokenizer())  # as written before checkpoints held them
    buffer = MemoryBuffer("resume", 2.05)
    buffer.offer(entry("stale", 3.0))
    with caplog.at_level(logging.WARNING, logger="qsgrpo.loop"):
        assert resume_step(job, make_learner(), buffer) == 2
    assert len(buffer) == 0
    assert "holds no buffer entries" in caplog.text



def test_a_redis_job_resumed_before_its_first_checkpoint_keeps_its_entries(redis_server, tmp_path, monkeypatch):
    """deploy/README: a crashed driver or a resumed job keeps the entries found so far. Before, a
    resume that found no checkpoint (the toy job checkpoints every 5 iterations) started like a fresh
    job and cleared the buffer; a fresh run still does. The policy, engine and loop are stand-ins
    (not under test); the buffer is a real RedisBuffer."""
    import qsgrpo.run as run
    from buffer.redis_buffer import RedisBuffer

    job = load_config(overrides={"out_dir": str(tmp_path / "run"), "evaluate": False, "buffer.backend": "redis",
                                 "buffer.url": redis_server, "buffer.namespace": "job-early"})
    buffer = RedisBuffer.from_url(redis_server, "job-early", job.hq_threshold)

    class Rollouts:  # what run_training asks of the rollouts, over the real buffer
        def __init__(self):
            self.buffer = buffer

        def buffer_size(self):
            return len(buffer)

    monkeypatch.setattr(run, "prepare_job", lambda job, progress=False, run_dir=None: run.JobPieces(
        None, None, None, None, [], Rollouts(), make_learner(), []))
    monkeypatch.setattr(run, "train", lambda *args, **kwargs: {"state": "succeeded", "step": job.iterations})
    buffer.offer(entry("found-before-the-crash", 2.3))
    resumed = run.run_training(job, resume=True)
    assert resumed["resumed_from"] == 0 and resumed["buffer_size"] == 1
    assert set(by_id(buffer)) == {"found-before-the-crash"}
    assert run.run_training(job)["buffer_size"] == 0  # a fresh run starts with B(xi) empty (Algorithm 1)
    buffer.clear()


def _write_rows(out_dir, lines):
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    (Path(out_dir) / "metrics.jsonl").write_text("".join(line + "\n" for line in lines))


def _steps(out_dir):
    import json

    return [json.loads(r)["step"] for r in (Path(out_dir) / "metrics.jsonl").read_text().splitlines()]


def test_two_runs_on_one_redis_keep_their_own_buffers_unless_told_to_share(redis_server, tmp_path, monkeypatch):
    """A command-line job's Redis buffer was namespaced by the job name alone, so two runs of the
    default name (different out_dirs) shared one: each trained on the other's entries, and the
    second's fresh start (`buffer.clear()`) emptied the first's (found by review). The default
    namespace now holds a digest of the resolved out_dir; a resume from it, however spelled, finds it."""
    from qsgrpo.config import JobConfig
    from qsgrpo.local import buffer_namespace, make_buffer

    monkeypatch.chdir(tmp_path)

    def config(out_dir: str, **buffer) -> JobConfig:
        return JobConfig.model_validate({"out_dir": out_dir,
                                         "buffer": {"backend": "redis", "url": redis_server, **buffer}})

    first, second = config("runs/a"), config("runs/b")
    assert first.name == second.name == "toy-qs-grpo"  # the default, not set by either
    a, b = make_buffer(first), make_buffer(second)
    assert a.offer(entry("s1", 2.2)) and len(a) == 1
    assert b.get("s1") is None
    b.clear()  # the second run's fresh start
    assert a.get("s1") == entry("s1", 2.2) and len(a) == 1
    for spelling in ("runs/a/", "./runs/a", str(tmp_path / "runs" / "a")):  # the resume of the first
        assert buffer_namespace(config(spelling)) == buffer_namespace(first)
        assert make_buffer(config(spelling)).get("s1") == entry("s1", 2.2)
    assert buffer_namespace(config("runs/b", namespace="shared")) == "shared"  # told to: one namespace
    assert make_buffer(config("runs/c", namespace="shared")).offer(entry("s2", 2.1))
    assert make_buffer(config("runs/d", namespace="shared")).get("s2") == entry("s2", 2.1)


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_every_buffer_of_a_job_gets_the_namespace_its_starting_process_resolved(tmp_path, monkeypatch, backend):
    """The default namespace resolves the out_dir, and a Ray rollout actor that opens its own Redis
    buffer runs in a working directory of Ray's: `build_backend` fixes the namespace first, so the
    job every backend piece gets carries it (Ray's actors stand in: only the job they get is read)."""
    import qsgrpo.run as run
    from qsgrpo.config import JobConfig
    from qsgrpo.local import buffer_namespace

    monkeypatch.chdir(tmp_path)
    job = JobConfig.model_validate({"out_dir": "runs/a", "ray": {"backend": backend},
                                    "buffer": {"backend": "redis", "url": "redis://127.0.0.1:1/0"}})
    expected, handed = buffer_namespace(job), []
    monkeypatch.setattr(run, "build_learner", lambda job, *args: handed.append(job))
    monkeypatch.setattr("actor.worker.RolloutWorker", lambda engine, buffer, tokenizer, job, processor: handed.append(job))
    monkeypatch.setattr(run, "make_buffer", lambda job: None)

    class Stand:
        def __init__(self, job, *args, **kwargs):
            handed.append(job)

        def wait(self):
            pass

        def ready(self):
            pass

    for name in ("JobPlacement", "RayRollouts"):
        monkeypatch.setattr(f"services.ray_backend.{name}", Stand)
    monkeypatch.setattr("services.ray_backend.ensure_ray", lambda job: None)
    monkeypatch.setattr("services.ray_learner.RayLearner", Stand)
    run.build_backend(job, tmp_path / "model", None, None)
    assert handed and {j.buffer.namespace for j in handed} == {expected}
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")  # where an actor may run: the relative out_dir resolves elsewhere
    assert buffer_namespace(handed[-1]) == expected != buffer_namespace(job)


def test_two_runs_of_one_name_join_ray_in_namespaces_of_their_own(tmp_path, monkeypatch):
    """Actor names are unique per Ray namespace, and a run's cleanup kills its actors by name: two CLI
    runs of one name on one cluster shared `qsgrpo-<name>`, and the second's failed start killed the
    first's actors (found by review). The namespace is the run's buffer namespace (its name and a
    digest of its out_dir); a resume from the same out_dir, however spelled, joins the same one.
    (`ray.init` stands in: only the namespace it is given is read.)"""
    import services.ray_backend as ray_backend
    from qsgrpo.config import JobConfig

    monkeypatch.chdir(tmp_path)
    joined = []
    monkeypatch.setattr(ray_backend.ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray_backend.ray, "init", lambda **kwargs: joined.append(kwargs["namespace"]))
    for out_dir in ("runs/a", "runs/b", "./runs/a/", str(tmp_path / "runs" / "a")):
        ray_backend.ensure_ray(JobConfig(out_dir=out_dir, ray={"backend": "ray"}))
    first, second, *again = joined
    assert first != second and first.startswith("qsgrpo-toy-qs-grpo-") and again == [first, first]


def test_a_resume_whose_latest_checkpoint_is_gone_is_refused_naming_the_newest_whole_one(job):
    """`latest` naming a step directory without its meta.json (pruned by hand) made a resume start
    over from step 0 and delete the run's metrics, with whole checkpoints beside it (found by
    review). It is refused, naming the newest whole one; the metrics stay."""
    from qsgrpo.config import ConfigRefused

    for step in (5, 10):
        save_checkpoint(job.out_dir, step, make_learner(), StubTokenizer())
    _write_rows(job.out_dir, ['{"step": 9}', '{"step": 10}'])
    shutil.rmtree(Path(job.out_dir) / "checkpoints" / "step_10")
    with pytest.raises(ConfigRefused, match=r"latest names step_10, which holds no meta.json .*point it at step_5"):
        resume_step(job, make_learner())
    assert _steps(job.out_dir) == [9, 10]


def test_a_resume_without_a_checkpoint_starts_its_metrics_over(job):
    """A crash before the first checkpoint (checkpoint_every 5, iterations 1-4): the resumed run starts at
    step 0 and appends its rows again. Before, metrics.jsonl then read 1, 2, 3, 1, 2, 3, 4."""
    _write_rows(job.out_dir, ['{"step": 1}', '{"step": 2}', '{"step": 3}'])
    assert resume_step(job, make_learner()) == 0
    assert _steps(job.out_dir) == []


def test_a_metrics_row_cut_by_a_crash_does_not_stop_the_resume(job, caplog):
    save_checkpoint(job.out_dir, 2, make_learner(), StubTokenizer(), buffer_entries=[])
    _write_rows(job.out_dir, ['{"step": 1}', '{"step": 2}', '{"step": 3}', '{"step": 4, "rew'])  # died mid-append
    with caplog.at_level(logging.WARNING, logger="qsgrpo.loop"):
        assert resume_step(job, make_learner(), MemoryBuffer("resume", 2.05)) == 2
    assert _steps(job.out_dir) == [1, 2] and "does not parse" in caplog.text


def stand_in_training(monkeypatch, warnings: tuple[str, ...] = ()) -> list[int]:
    """`run_training` with stand-ins for the policy, engine and loop (what it does around them is
    under test), the job built with `warnings`: the list it returns gets the iterations of each job
    that is built."""
    import qsgrpo.run as run

    class Rollouts:
        buffer = None

        def buffer_size(self):
            return 0

        def push_weights(self, weights, version):
            pass

    built: list[int] = []

    def prepare(job, progress=False, run_dir=None):
        built.append(job.iterations)
        return run.JobPieces(None, None, None, None, [], Rollouts(), make_learner(), list(warnings))

    monkeypatch.setattr(run, "prepare_job", prepare)
    monkeypatch.setattr(run, "train", lambda *args, **kwargs: {"state": "succeeded"})
    return built


def test_a_fresh_start_removes_the_last_runs_evaluations_and_a_resume_reports_its_own_before(tmp_path,
                                                                                              monkeypatch):
    """Found by review: a fresh run that does not evaluate (or stops first) left the previous run's
    eval_before.json and eval_after.json beside its own metrics; and a resumed run's summary had no
    "before" evaluation, which only the run's start makes. (Stand-ins for the policy, engine and
    loop: what run_training does around them is under test.)"""
    import json

    import qsgrpo.run as run

    stand_in_training(monkeypatch)
    out = tmp_path / "run"
    out.mkdir()
    for name in ("eval_before.json", "eval_after.json"):
        (out / name).write_text('{"held_out": {"reward": 0.1}}')  # an earlier run's
    job = load_config(overrides={"out_dir": str(out), "evaluate": False, "buffer.backend": "memory"})
    assert run.run_training(job)["evaluation"] == {}
    assert not (out / "eval_before.json").exists() and not (out / "eval_after.json").exists()
    before = {"held_out": {"reward": 0.2}, "held_out_hard": {}}
    (out / "eval_before.json").write_text(json.dumps(before))  # as this run's start would have written it
    summary = run.run_training(job, resume=True)
    assert summary["evaluation"] == {"before": before}
    assert json.loads((out / "summary.json").read_text())["evaluation"] == {"before": before}


@pytest.mark.parametrize("ending", ["returns", "raises"])
def test_a_run_closes_its_engine_however_it_ends(tmp_path, monkeypatch, ending):
    """Found by review: run_training never closed the engine it made, so a second job in the same
    process (a test, a notebook) ran beside the first's KV cache. (Stand-ins for the policy and the
    loop; the engine is a stand-in that records its close.)"""
    import qsgrpo.run as run

    stand_in_training(monkeypatch)
    closed = []

    class Engine:
        def close(self):
            closed.append(True)

    prepare = run.prepare_job
    monkeypatch.setattr(run, "prepare_job", lambda *a, **k: dataclasses.replace(prepare(*a, **k), engine=Engine()))
    if ending == "raises":
        def fails(*args, **kwargs):
            raise RuntimeError("the loop failed")
        monkeypatch.setattr(run, "train", fails)
    job = load_config(overrides={"out_dir": str(tmp_path / "run"), "evaluate": False, "buffer.backend": "memory"})
    if ending == "raises":
        with pytest.raises(RuntimeError, match="the loop failed"):
            run.run_training(job)
    else:
        run.run_training(job)
    assert closed == [True]


def test_a_resume_refuses_an_sft_policy_that_is_not_the_one_the_run_started_from(tmp_path, monkeypatch):
    """The checkpoint holds the trained policy, but the KL reference is read from the SFT directory
    again at a resume: a toy cache rebuilt meanwhile (another CPU builds another policy) or another
    model under policy.model_path changed it silently (found by review). The run keeps the policy's
    digest at its start, and a resume refuses another; a fresh start takes the new one."""
    import qsgrpo.run as run
    from qsgrpo.config import ConfigRefused

    model, out = tmp_path / "model", tmp_path / "run"
    (model / "sub").mkdir(parents=True)
    out.mkdir()
    (model / "config.json").write_text("{}")
    (model / "model.safetensors").write_bytes(b"\x00" * 64)
    (model / "sub" / "tokenizer.json").write_text("{}")
    run.keep_or_check_policy(model, out, "policy.model_path")
    assert (out / run.POLICY_DIGEST).read_text().strip() == run.policy_digest(model)
    run.keep_or_check_policy(model, out, "policy.model_path")  # the same policy: a resume goes on
    (model / "model.safetensors").write_bytes(b"\x00" * 63 + b"\x01")  # one byte of the weights
    with pytest.raises(ConfigRefused, match=r"policy.model_path: the SFT policy at .*model is not the one this run "
                                            r"started from"):
        run.keep_or_check_policy(model, out, "policy.model_path")
    (model / "model.safetensors").write_bytes(b"\x00" * 64)
    (model / "sub" / "tokenizer.json").rename(model / "tokenizer.json")  # the same bytes under another name
    with pytest.raises(ConfigRefused):
        run.keep_or_check_policy(model, out, "policy.cache_dir")
    stand_in_training(monkeypatch)  # a fresh start drops the kept digest with the rest of the last run
    run.run_training(load_config(overrides={"out_dir": str(out), "evaluate": False, "buffer.backend": "memory"}))
    assert not (out / run.POLICY_DIGEST).exists()


def test_a_start_that_fails_after_its_engine_closes_it(tmp_path, monkeypatch):
    """prepare_job starts the engine for a toy selection before steps that can still refuse the job
    (no hard samples, repeated ids, the backend); such a refusal left the engine open (found by
    review). Stand-ins for the policy, the tokenizer and the engine (what prepare_job does around
    them is under test)."""
    import qsgrpo.run as run
    from qsgrpo.config import ConfigRefused

    closed = []

    class Engine:
        def close(self):
            closed.append(True)

    monkeypatch.setattr(run, "prepare_policy", lambda job, progress: (tmp_path / "model", tmp_path / "data", None))
    monkeypatch.setattr("policy.tokenizer.load_tokenizer", lambda model_dir: object())
    monkeypatch.setattr("learner.model.vlm_processor", lambda model_dir: None)
    monkeypatch.setattr("actor.worker.close_step_id", lambda tokenizer, mode: 2)
    monkeypatch.setattr(run, "driver_needs_engine", lambda *args: True)
    monkeypatch.setattr(run, "make_engine", lambda job, model_dir: Engine())

    def no_hard_samples(*args):
        raise ConfigRefused("no hard samples to train on")

    monkeypatch.setattr(run, "hard_samples", no_hard_samples)
    with pytest.raises(ConfigRefused, match="no hard samples"):
        run.prepare_job(load_config(overrides={"out_dir": str(tmp_path / "run")}))
    assert closed == [True]


def test_a_resume_refuses_a_changed_config_but_may_run_longer(tmp_path, monkeypatch):
    """The checkpoint brings back the optimiser's lr, weight decay and schedule from the first run's
    config while every other setting would come from the new one, and config.json would then be
    overwritten with the new one. So a resume with another optim.lr (or search.k, ...) is refused
    before anything is built; more iterations, evaluation and placement may change. The policy,
    engine and loop are stand-ins (not under test)."""
    import qsgrpo.run as run

    built = stand_in_training(monkeypatch)
    base = {"out_dir": str(tmp_path / "run"), "evaluate": False, "buffer.backend": "memory"}
    run.run_training(load_config(overrides=base))
    saved = (tmp_path / "run" / "config.json").read_text()
    with pytest.raises(ValueError, match=r"optim\.lr was 5e-05, now 0\.001, search\.k was 6, now 4"):
        run.run_training(load_config(overrides={**base, "optim.lr": 1e-3, "search.k": 4}), resume=True)
    assert (tmp_path / "run" / "config.json").read_text() == saved and built == [10]  # refused before any work
    # buffer.namespace may change too: a run from before the out_dir digest resumes onto its entries,
    # kept under the job name alone (found by review)
    run.run_training(load_config(overrides={**base, "iterations": 20, "evaluate": True, "ray.rollout_actors": 3,
                                            "buffer.namespace": "toy-qs-grpo"}), resume=True)
    assert built == [10, 20]
    base["buffer.namespace"] = "toy-qs-grpo"  # what the run's config.json holds now
    # Fewer iterations than the run has (a `--resume` that forgot `--set iterations=20`) are refused too.
    with pytest.raises(ValueError, match=r"iterations was 20, now 10 .*may raise iterations \(and, on its own "
                                         r"policy.model_path, engine.max_model_len\), not lower them"):
        run.run_training(load_config(overrides=base), resume=True)
    assert built == [10, 20]


@pytest.mark.parametrize("change, key", [
    ({"mode": "grpo"}, "mode"), ({"seed": 7}, "seed"), ({"reward": "nuscenes"}, "reward"),
    ({"policy": {"preset": "tiny"}}, "policy.preset"), ({"policy": {"cache_dir": "elsewhere"}}, "policy.cache_dir"),
    ({"search": {"temperature": 0.7}}, "search.temperature"), ({"group": {"g": 4}}, "group.g"),
    ({"buffer": {"backend": "redis", "url": "redis://127.0.0.1:1/0"}}, "buffer.backend"),
    ({"buffer": {"hq_threshold": 1.6}}, "buffer.hq_threshold"), ({"optim": {"beta": 0.01}}, "optim.beta"),
    ({"data": {"samples_per_iteration": 4}}, "data.samples_per_iteration"),
])
def test_a_resume_refuses_each_change_to_what_trains_naming_it(tmp_path, change, key):
    """README: a resume may raise iterations, turn evaluation on or off or change placement (ray.*,
    optim.device, buffer.url, buffer.namespace), and refuses, naming them, changes to anything that
    trains: the mode, the policy, the search, the groups, the buffer's backend and threshold, ..."""
    from qsgrpo.config import ConfigRefused, JobConfig
    from qsgrpo.run import refuse_changed_resume

    saved = tmp_path / "config.json"
    saved.write_text(JobConfig().model_dump_json())
    with pytest.raises(ConfigRefused) as refused:
        refuse_changed_resume(JobConfig.model_validate(change), saved)
    assert f"{key} was " in str(refused.value)


def test_a_resume_takes_every_documented_placement_change_at_once(tmp_path):
    from qsgrpo.config import JobConfig
    from qsgrpo.run import refuse_changed_resume

    saved = tmp_path / "config.json"
    saved.write_text(JobConfig().model_dump_json())
    placement = {"iterations": 20, "evaluate": False, "optim": {"device": "cpu"},
                 "ray": {"backend": "ray", "rollout_actors": 3},
                 "buffer": {"url": "redis://127.0.0.1:2/0", "namespace": "other", "outage_s": 5}}
    refuse_changed_resume(JobConfig.model_validate(placement), saved)  # all of these may change


def test_a_resume_may_raise_the_engines_context_but_not_lower_it(tmp_path):
    """A prompt that leaves no room fails the job at the same iteration on every resume
    (`loop.to_train_group`), and the cure its message names, a longer context, was refused (found
    by review). A resume on its own model may raise engine.max_model_len; lowered, a prompt the run
    trained on might no longer fit. A toy policy's prompts always fit, and its evaluations, which a
    longer context changes, compare the run's before and after: refused there."""
    from qsgrpo.config import ConfigRefused, JobConfig
    from qsgrpo.run import refuse_changed_resume

    def job(max_model_len: int) -> JobConfig:  # a model of its own: the toy's context is 1024 positions
        return JobConfig.model_validate({"policy": {"model_path": str(tmp_path / "model")},
                                         "data": {"hard_split": str(tmp_path / "hard.jsonl")},
                                         "engine": {"max_model_len": max_model_len}})

    saved = tmp_path / "config.json"
    saved.write_text(job(2048).model_dump_json())
    refuse_changed_resume(job(4096), saved)
    with pytest.raises(ConfigRefused, match=r"engine\.max_model_len was 2048, now 2047 "):
        refuse_changed_resume(job(2047), saved)
    saved.write_text(JobConfig.model_validate({"engine": {"max_model_len": 512}}).model_dump_json())
    with pytest.raises(ConfigRefused, match=r"engine\.max_model_len was 512, now 1024 "):  # a toy policy's
        refuse_changed_resume(JobConfig(), saved)


def test_the_saved_config_keeps_no_redis_password_and_still_resumes(tmp_path, monkeypatch):
    """A service job's driver puts the service's Redis URL, password included, into the job's
    buffer.url; config.json sits on the jobs volume, so it keeps the URL without the password
    (`without_password`), and a resume with the full URL is still the same run. The policy,
    engine and loop are stand-ins (not under test)."""
    import json

    import qsgrpo.run as run

    stand_in_training(monkeypatch)
    job = load_config(overrides={"out_dir": str(tmp_path / "run"), "evaluate": False,
                                 "buffer.url": "redis://:s3cr@t:pw@127.0.0.1:6390/0"})
    run.run_training(job)
    text = (tmp_path / "run" / "config.json").read_text()
    assert "s3cr" not in text and json.loads(text)["buffer"]["url"] == "redis://:***@127.0.0.1:6390/0"
    run.run_training(job, resume=True)  # not refused: buffer.url may change on a resume
    assert run.without_password("redis://user:a@b@h:1/0?password=x&db=2") == "redis://user:***@h:1/0?password=***&db=2"
    assert run.without_password("redis://tok@h/0") == "redis://***@h/0"
    for raw in ("redis://:pa?ss@h:6379/0", "redis://:p/a#ss@h:6379/0", "redis://u:p#w@h/0"):  # urlsplit ends the netloc early
        assert "pa?ss" not in run.without_password(raw) and "#" not in run.without_password(raw).split("@")[0], raw
    assert run.without_password("redis://:pa?ss@h:6379/0") == "redis://:***@h:6379/0"
    assert run.without_password("redis://127.0.0.1:6379/0") == "redis://127.0.0.1:6379/0"
    for kept in ("unix:///run/r.sock?db=1", "redis://h:6379/0?client_name=a@b", "unix:///run/a@b.sock?db=1",
                 "redis://h/0?username=alice@corp", "REDIS://h:1/0"):  # no password: as written (a review's cases)
        assert run.without_password(kept) == kept
    assert run.without_password("redis://u:pw@h/0?client_name=x@y") == "redis://u:***@h/0?client_name=x@y"
    assert run.without_password("UNIX:///s.sock?password=pw") == "UNIX:///s.sock?password=***"
    assert run.without_password("rediss://h:6380/0?ssl_password=pw") == "rediss://h:6380/0?ssl_password=***"
    assert run.without_password("redis://pa/ss@h") == "redis://***@h"  # redis-py reads host `pa`: hidden anyway


def test_no_url_redis_reads_a_password_from_keeps_any_of_it():
    """Found by review: the raw text's last `@` was taken for the end of the user-info first, so a
    query password holding `@` (`?password=s3cr@t:pw`) was cut there and the saved URL kept `t:pw`;
    with `]` after the `@` urllib then raised. The passwords here are built of `Q`, `Z` and URL
    delimiters (nothing else in the URLs holds a `Q` or a `Z`); only URLs from which redis-py
    reads exactly that password are checked for a leak, every URL for not raising."""
    import random

    from redis.connection import parse_url

    import qsgrpo.run as run

    assert run.without_password("redis://127.0.0.1:6379/0?password=s3cr@t:pw") == "redis://127.0.0.1:6379/0?password=***"
    rng, checked = random.Random(0), 0
    forms = ("redis://:{p}@h:6379/0", "redis://user:{p}@h:6379/0", "redis://h:6379/0?password={p}",
             "redis://h:6379/0?db=1&password={p}&x=y", "unix:///s.sock?password={p}")
    for _ in range(5000):
        password = "Q" + "".join(rng.choice("QZQZ@:/?#[]&=%ab1") for _ in range(rng.randint(0, 8))) + "Z"
        url = rng.choice(forms).format(p=password)
        try:
            read = parse_url(url).get("password")
        except ValueError:
            read = None
        saved = run.without_password(url)
        if read == password:
            checked += 1
            assert "Q" not in saved and "Z" not in saved, (url, saved)
    assert checked > 1000


def test_the_hard_held_out_set_comes_only_from_the_sft_policys_evaluation(tmp_path, monkeypatch, caplog):
    """Found by review: with `evaluate` turned on at a resume there was no "before" evaluation, and the
    first one, of the trained policy, chose the hard held-out ids. Now only "before" writes them; an
    evaluation without them reports the held-out set alone. (The evaluation itself is a stand-in.)"""
    import json

    import policy.evaluate
    import qsgrpo.run as run
    from driving.datasets import write_jsonl
    from driving.scenes import generate_samples

    data = tmp_path / "data"
    data.mkdir()
    write_jsonl(data / "test.jsonl", generate_samples(6, seed=3))
    hard_for = {"sft": {0, 2}, "trained": {1, 3, 5}}
    policy_now = ["trained"]

    def evaluate_samples(engine, tokenizer, samples, benchmark):
        records = [{"sample_id": s.sample_id, "i": i} for i, s in enumerate(samples)]
        return {"n": len(records)}, records

    monkeypatch.setattr(policy.evaluate, "evaluate_samples", evaluate_samples)
    monkeypatch.setattr(policy.evaluate, "summarize", lambda records: {"n": len(records)})
    monkeypatch.setattr(policy.evaluate, "is_hard", lambda r, *a: r["i"] in hard_for[policy_now[0]])
    job = load_config(overrides={"out_dir": str(tmp_path / "run"), "eval_samples": 6})
    (tmp_path / "run").mkdir()
    with caplog.at_level(logging.WARNING, logger="qsgrpo.run"):
        after = run.evaluate_sets(job, None, None, data, "after")  # a resume that turned evaluation on
    assert after["held_out"] == {"n": 6} and after["held_out_hard"] == {} and "no hard held-out set" in caplog.text
    assert not (tmp_path / "run" / "hard_test_ids.json").exists()
    policy_now[0] = "sft"
    assert run.evaluate_sets(job, None, None, data, "before")["held_out_hard"] == {"n": 2}
    ids = json.loads((tmp_path / "run" / "hard_test_ids.json").read_text())
    policy_now[0] = "trained"  # the trained policy's hard samples differ; the set stays the SFT policy's
    assert run.evaluate_sets(job, None, None, data, "after")["held_out_hard"] == {"n": 2}
    assert json.loads((tmp_path / "run" / "hard_test_ids.json").read_text()) == ids


def test_a_resume_may_not_change_the_held_out_set(tmp_path, monkeypatch):
    import qsgrpo.run as run

    stand_in_training(monkeypatch)
    base = {"out_dir": str(tmp_path / "run"), "evaluate": False, "buffer.backend": "memory"}
    run.run_training(load_config(overrides=base))
    with pytest.raises(ValueError, match=r"eval_samples was 64, now 128"):
        run.run_training(load_config(overrides={**base, "eval_samples": 128}), resume=True)
    run.run_training(load_config(overrides={**base, "evaluate": True}), resume=True)  # on or off may change


def test_a_checkpoint_is_on_disk_before_latest_names_it(job, monkeypatch):
    """A power cut after `latest` names a checkpoint must find that checkpoint's files on disk: only
    `latest` was flushed (fsync), so the disk could hold a `latest` naming a checkpoint whose
    learner.pt it had not received yet, and the job could not resume (found by review). Recorded
    here: every file and directory of the checkpoint is flushed before the rename that puts it in
    place, the rename is flushed before `latest` is written, and `latest` after it is written."""
    import os as os_module

    import qsgrpo.checkpoint as checkpoint

    events: list[tuple[str, str]] = []
    fsync, replace = os_module.fsync, os_module.replace

    def recording_fsync(fd):
        events.append(("fsync", os_module.readlink(f"/proc/self/fd/{fd}")))
        fsync(fd)

    def recording_replace(src, dst):
        events.append(("replace", str(dst)))
        replace(src, dst)

    monkeypatch.setattr(checkpoint.os, "fsync", recording_fsync)
    monkeypatch.setattr(checkpoint.os, "replace", recording_replace)
    final = save_checkpoint(job.out_dir, 4, make_learner(), StubTokenizer(), buffer_entries=[entry("a", 2.2)])
    root = final.parent.resolve()
    moved = events.index(("replace", str(final)))
    tmp = str(root / ".tmp_step_4")
    flushed_before = {path for kind, path in events[:moved] if kind == "fsync"}
    written = {str(p).replace(str(final.resolve()), tmp) for p in final.resolve().rglob("*")}
    assert written and written | {tmp} <= flushed_before  # every file and directory, before the rename
    latest = events.index(("replace", str(root / "latest")))
    assert ("fsync", str(root)) in events[moved:latest]  # the rename, before latest names it
    assert events[-1] == ("fsync", str(root))  # and latest's own rename


@pytest.mark.parametrize("refusal, raises", [(errno.EINVAL, False), (errno.EOPNOTSUPP, False), (errno.EIO, True)])
def test_a_filesystem_that_cannot_flush_a_directory_still_gets_its_checkpoint(job, monkeypatch, refusal, raises):
    """Some network and FUSE filesystems refuse fsync on a directory (EINVAL, ENOTSUP): the write
    raised after its rename had landed, so every checkpoint failed its job there (noted in session
    31). Such a refusal is now left to the filesystem; a real I/O error (EIO) still raises."""
    import os as os_module
    import stat

    import qsgrpo.checkpoint as checkpoint

    fsync = os_module.fsync

    def refusing_directories(fd):
        if stat.S_ISDIR(os_module.fstat(fd).st_mode):
            raise OSError(refusal, os_module.strerror(refusal))
        fsync(fd)

    monkeypatch.setattr(checkpoint.os, "fsync", refusing_directories)
    if raises:
        with pytest.raises(OSError) as refused:
            save_checkpoint(job.out_dir, 5, make_learner(), StubTokenizer())
        assert refused.value.errno == errno.EIO
        return
    final = save_checkpoint(job.out_dir, 5, make_learner(), StubTokenizer(), buffer_entries=[entry("a", 1.5)])
    assert latest_checkpoint(job.out_dir) == final and load_buffer_entries(final)[0].sample_id == "a"


def test_a_checkpoint_saves_the_policy_without_a_copy_on_its_device(job, monkeypatch):
    """The learner's parameters are views of one flat buffer, which `save_pretrained` took for shared
    tensors and cloned one by one on their device, a GPU an engine may share (found by review). The
    policy is now saved from a CPU copy of its own: nothing of the flat buffer is cloned."""
    import torch

    learner = make_learner()
    flat = {p.untyped_storage().data_ptr() for p in learner.policy.parameters()}
    assert len(flat) == 1  # one buffer (per dtype)
    clone, cloned = torch.Tensor.clone, []

    def recording_clone(tensor, *args, **kwargs):
        cloned.append(tensor.untyped_storage().data_ptr())
        return clone(tensor, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "clone", recording_clone)
    final = save_checkpoint(job.out_dir, 1, learner, StubTokenizer())
    monkeypatch.undo()
    assert not flat & set(cloned)
    from learner.model import load_policy

    saved = load_policy(final / "policy")
    assert all(torch.equal(saved.state_dict()[k], v) for k, v in learner.policy.state_dict().items())
