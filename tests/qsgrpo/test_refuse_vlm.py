"""A vision-language checkpoint is refused when a job starts, with a message naming the field,
before any engine or hard-sample selection runs (docs/POLICY.md, "VLM policies")."""
from __future__ import annotations

import pytest

from qsgrpo.config import JobConfig
from qsgrpo.run import prepare_job, refuse_vlm
from tests.learner.tiny_vlm import tiny_qwen2_vl


def test_a_vlm_checkpoint_is_refused_at_job_start(tmp_path, monkeypatch):
    tiny_qwen2_vl().config.save_pretrained(tmp_path)  # AutoConfig is all the check reads
    job = JobConfig.model_validate({"policy": {"model_path": str(tmp_path)}, "out_dir": str(tmp_path / "out"),
                                    "data": {"hard_split": str(tmp_path / "hard.jsonl")}})
    import qsgrpo.run

    def no_engine(*args, **kwargs):
        raise AssertionError("an engine was built before the refusal")

    monkeypatch.setattr(qsgrpo.run, "make_engine", no_engine)
    with pytest.raises(ValueError, match=r"policy.model_path .* is a vision-language checkpoint"):
        prepare_job(job)


def test_the_toy_text_policy_is_not_refused(toy_cache):
    assert refuse_vlm(toy_cache / "tiny" / "model") is None
