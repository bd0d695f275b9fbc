"""A VLM policy on the Ray backend (services/ray_backend.py): the rollout actors prompt it through its
processor with the samples' frames, the learner actor teacher-forces with them, and the engine and
learner agree on every sampled token's log-prob (docs/POLICY.md, "VLM policies"). The policy is
tests/vlm_policy.py's Idefics3 on the tiny toy policy; `local_ray` is tests/services/conftest.py's."""
from __future__ import annotations

import ray

from policy.prompting import prompt_inputs
from qsgrpo.config import JobConfig
from tests.vlm_policy import assert_learner_matches_engine


def test_ray_rollout_actors_send_a_vlms_frames_and_its_learner_reads_them(local_ray, vlm_policy, tmp_path):
    from learner.model import vlm_processor
    from qsgrpo.loop import to_train_group
    from services.ray_backend import RayRollouts
    from services.ray_learner import RayLearner

    model_dir, samples = vlm_policy
    job = JobConfig.model_validate({
        "name": "vlm-ray", "mode": "grpo", "iterations": 1, "evaluate": False, "out_dir": str(tmp_path / "run"),
        "policy": {"model_path": str(model_dir)}, "data": {"hard_split": "unused.jsonl"},
        "search": {"max_tokens": 320}, "group": {"g": 3},
        "engine": {"max_model_len": 1024, "kv_cache_gib": 1 / 16},
        "ray": {"backend": "ray", "rollout_actors": 1, "cpus_per_actor": 0.5, "learner_cpus": 0.5}})
    processor = vlm_processor(model_dir)
    learner = RayLearner(job, str(model_dir))
    rollouts = RayRollouts(job, str(model_dir))
    try:
        groups, stats = rollouts.rollout(samples[:2], learner.version)
        assert stats["reward_errors"] == 0 and [g.sample_id for g in groups] == [s.sample_id for s in samples[:2]]
        for group, sample in zip(groups, samples):
            prefix, frames = prompt_inputs(sample, processor.tokenizer, processor)
            assert group.images == frames == tuple(sample.input.frames) and tuple(group.prompt_ids) == prefix
        train = [to_train_group(g) for g in groups]
        # the reference is the policy the engines hold (version 0)
        shares = ray.get(learner.ref_logprobs(train))  # one list per learner rank (here one), in group order
        assert_learner_matches_engine(groups, [rows for share in shares for rows in share])
    finally:
        rollouts.close()
        learner.close()
