"""JobConfig: delta_hq is a threshold on the reward the job trains on (SPEC 1); settings that could
only fail once the job has started are refused here."""
from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from driving import rewards
from qsgrpo.config import JobConfig


def test_the_defaults_are_the_specs_constants():
    """Every constant the SPEC fixes is the default a job gets without setting it."""
    c = JobConfig()
    assert (c.search.k, c.search.b, c.search.d, c.search.c_puct, c.search.prior) == (6, 8, 5, 1.5, "geometric")  # SPEC 3
    assert c.group.g == 8  # SPEC 5
    assert (c.optim.clip_eps, c.optim.beta, c.optim.adv_eps) == (0.2, 0.001, 1e-4)  # SPEC 6
    assert (c.optim.warmup_ratio, c.optim.max_grad_norm, c.optim.updates_per_iteration) == (0.03, 1.0, 1)
    assert (c.data.samples_per_iteration, c.seed, c.mode) == (8, 42, "qs_grpo")
    assert (c.data.l2_threshold, c.data.pdms_threshold) == (0.5, 0.80)  # SPEC 7


@pytest.mark.parametrize("fields, loc", [
    ({"group": {"g": 1}}, ("group", "g")),  # a group of one has advantage 0: nothing to compare
    ({"optim": {"clip_eps": 1.0}}, ("optim", "clip_eps")),  # 1 - eps would be 0: no lower clip
    ({"data": {"pdms_threshold": 1.5}}, ("data", "pdms_threshold")),  # PDMS is at most 1: every sample hard
])
def test_settings_that_would_train_on_nothing_true_are_refused(fields, loc):
    with pytest.raises(ValidationError) as refused:
        JobConfig.model_validate(fields)
    assert [e["loc"] for e in refused.value.errors()] == [loc]


@pytest.mark.parametrize("fields, expected", [
    ({}, 2.05),                                                # navsim by default
    ({"benchmark": "nuscenes"}, 1.8),
    ({"benchmark": "navsim", "reward": "nuscenes"}, 1.8),      # the reward's scale, not the benchmark's
    ({"benchmark": "nuscenes", "reward": "navsim"}, 2.05),
    ({"reward": "nuscenes", "buffer": {"hq_threshold": 1.6}}, 1.6),
])
def test_delta_hq_follows_the_reward_unless_set(fields, expected):
    assert JobConfig.model_validate(fields).hq_threshold == expected


def test_a_reward_without_a_spec_threshold_needs_one_set(monkeypatch):
    monkeypatch.setitem(rewards.REWARDS, "lane_keeping", rewards.nuscenes_reward)
    with pytest.raises(ValidationError, match="buffer.hq_threshold"):
        JobConfig.model_validate({"reward": "lane_keeping"})
    assert JobConfig.model_validate({"reward": "lane_keeping", "buffer": {"hq_threshold": 1.5}}).hq_threshold == 1.5


def test_an_own_policy_needs_its_hard_split():
    with pytest.raises(ValidationError, match="data.hard_split is required") as refused:
        JobConfig.model_validate({"policy": {"model_path": "models/sft"}})
    assert [e["loc"] for e in refused.value.errors()] == [("data",)]
    JobConfig.model_validate({"policy": {"model_path": "models/sft"}, "data": {"hard_split": "hard.jsonl"}})
    JobConfig.model_validate({"data": {"max_hard_samples": 4}})  # the toy policy selects its own


def test_a_toy_engine_cannot_be_longer_than_the_toy_model():
    from policy.toymodel import MODEL_SIZES

    from qsgrpo.config import TOY_MAX_POSITIONS

    assert {size.max_positions for size in MODEL_SIZES.values()} == {TOY_MAX_POSITIONS}
    with pytest.raises(ValidationError, match="beyond the toy policy's 1024 positions") as refused:
        JobConfig.model_validate({"policy": {"preset": "tiny"}, "engine": {"max_model_len": 4096}})
    assert [e["loc"] for e in refused.value.errors()] == [("engine",)]
    assert JobConfig.model_validate({"engine": {"max_model_len": 1024}}).engine.max_model_len == 1024
    own = {"policy": {"model_path": "models/sft"}, "data": {"hard_split": "h.jsonl"}, "engine": {"max_model_len": 4096}}
    assert JobConfig.model_validate(own).engine.max_model_len == 4096  # an own model's length is its own


def test_the_learner_takes_its_compute_dtype_and_several_ranks_only_on_ray():
    from qsgrpo.local import learner_settings

    assert learner_settings(JobConfig.model_validate({})).compute_dtype == "float32"
    assert learner_settings(JobConfig.model_validate({"optim": {"compute_dtype": "bfloat16"}})).compute_dtype == "bfloat16"
    with pytest.raises(ValidationError, match="ray.learner_workers = 2 needs ray.backend = 'ray'") as refused:
        JobConfig.model_validate({"ray": {"learner_workers": 2}})
    assert [e["loc"] for e in refused.value.errors()] == [("ray",)]
    assert JobConfig.model_validate({"ray": {"backend": "ray", "learner_workers": 2}}).ray.learner_workers == 2


def test_the_job_picks_the_learning_rate_schedule_and_cosine_decays_over_all_its_steps():
    from learner.learner import LRSchedule
    from qsgrpo.local import learner_settings

    def multipliers(config):
        s = learner_settings(JobConfig.model_validate(config))
        schedule = LRSchedule(s.warmup_ratio, s.total_steps, s.schedule)
        return [schedule(k) for k in range(s.total_steps)]

    # 10 iterations x 2 updates = 20 steps; warm-up ceil(0.1 * 20) = 2 steps
    base = {"iterations": 10, "optim": {"updates_per_iteration": 2, "warmup_ratio": 0.1}}
    assert multipliers(base) == [0.5, 1.0] + [1.0] * 18  # constant by default
    cosine = multipliers({**base, "optim": {**base["optim"], "schedule": "cosine"}})
    assert cosine[:2] == [0.5, 1.0] and cosine[2] == 1.0
    assert cosine[11] == pytest.approx(0.5 * (1 + math.cos(math.pi * 9 / 18)))  # halfway through the decay
    assert all(a > b for a, b in zip(cosine[2:], cosine[3:])) and 0 < cosine[-1] < 0.01
    with pytest.raises(ValidationError) as refused:
        JobConfig.model_validate({"optim": {"schedule": "linear"}})
    assert [e["loc"] for e in refused.value.errors()] == [("optim", "schedule")]


@pytest.mark.parametrize("fields, loc", [
    ({"out_dir": ""}, ("out_dir",)),
    ({"policy": {"cache_dir": ""}}, ("policy", "cache_dir")),
    ({"policy": {"model_path": ""}, "data": {"hard_split": "hard.jsonl"}}, ("policy", "model_path")),
    ({"policy": {"model_path": "models/sft"}, "data": {"hard_split": ""}}, ("data", "hard_split")),
])
def test_an_empty_path_is_refused_naming_its_field(fields, loc):
    """Found by review: `hard_split: ""` passed the "required with model_path" check and failed at the
    start as `FileNotFoundError: ''`; an empty out_dir was the working directory."""
    with pytest.raises(ValidationError) as refused:
        JobConfig.model_validate(fields)
    assert [e["loc"] for e in refused.value.errors()] == [loc]


@pytest.mark.parametrize("url, ok", [
    ("redis://127.0.0.1:6379/0", True), ("rediss://:secret@cache.example:6380/2", True),
    ("unix:///run/redis.sock?db=1", True), ("REDIS://host:6379", True), ("redis://:a/b@host:6379/0", False),
    ("localhost:6379", False), ("http://127.0.0.1:6379", False), ("", False), ("127.0.0.1", False),
])
def test_a_redis_buffers_url_must_be_one_redis_reads(url, ok, monkeypatch):
    """Found by review: `buffer.url=localhost:6379` was accepted, and the job failed once its engine had
    started and its hard samples were selected, with redis-py's ValueError naming no field. Now a job
    with the redis backend is refused before anything starts (`qsgrpo train` prints it as a config
    error and exits 2); a memory-buffer job never reads the URL, and a run's saved config may hold
    one that no longer parses (qsgrpo.run.refuse_unusable_buffer_url). The verdicts are redis-py's
    own: what `Redis.from_url` accepts passes, what it refuses is refused."""
    import redis

    from qsgrpo.config import ConfigRefused
    from qsgrpo.run import refuse_unusable_buffer_url

    def redis_reads(u: str) -> bool:
        try:
            redis.Redis.from_url(u)
        except ValueError:
            return False
        return True

    assert redis_reads(url) == ok
    job = JobConfig.model_validate({"buffer": {"backend": "redis", "url": url}})
    if ok:
        refuse_unusable_buffer_url(job)
    else:
        with pytest.raises(ConfigRefused, match="^buffer.url: not a Redis URL"):
            refuse_unusable_buffer_url(job)
    refuse_unusable_buffer_url(JobConfig.model_validate({"buffer": {"url": url}}))  # memory: never read
    if not ok:  # and a caller of prepare_job alone (bench_learner) is refused before the policy is built
        import qsgrpo.run as run

        def build(*args, **kwargs):
            raise AssertionError("the policy was prepared before the URL was checked")

        monkeypatch.setattr(run, "prepare_policy", build)
        with pytest.raises(ConfigRefused, match="^buffer.url"):
            run.prepare_job(job)
