"""`engine.max_model_len` against the toy build's prompt lengths (its manifest): a context that
cannot hold the longest prompt is refused when the job starts, before an engine exists (vLLM would
refuse the prompt at the first generate); one that holds the prompt but not the prompt plus the
response budget is warned about."""
from __future__ import annotations

import json

import pytest

from qsgrpo.config import load_config
from qsgrpo.run import budget_warnings, prepare_job, refuse_short_context, small_hard_set_warning

MANIFEST = {"prompt_tokens": {"min": 147.0, "p50": 187.0, "p95": 230.0, "max": 277.0},
            "response_tokens": {"min": 133.0, "p50": 167.0, "p95": 209.0, "max": 254.0}}


def job(**overrides):
    return load_config(overrides={"search.max_tokens": 300, **overrides})


@pytest.mark.parametrize("max_model_len", [64, 276, 277, 278])  # 278: no room for one response token
def test_a_context_that_cannot_hold_the_longest_prompt_is_refused(max_model_len):
    with pytest.raises(ValueError, match=rf"engine.max_model_len = {max_model_len} does not hold .* 277 tokens"):
        refuse_short_context(job(**{"engine.max_model_len": max_model_len}), MANIFEST)


def test_a_context_shorter_than_prompt_plus_budget_is_warned_about():
    assert refuse_short_context(job(**{"engine.max_model_len": 279}), MANIFEST) is None
    [warning] = budget_warnings(job(**{"engine.max_model_len": 577}), MANIFEST)  # room 577 - 1 - 277 = 299 < 300
    assert "engine.max_model_len = 577" in warning and "277 tokens" in warning
    assert budget_warnings(job(**{"engine.max_model_len": 578}), MANIFEST) == []
    assert budget_warnings(job(), None) == []  # a model_path job has no manifest


def test_the_job_is_refused_before_its_engine_starts(tmp_path, toy_cache, monkeypatch):
    import qsgrpo.run

    longest = json.loads((toy_cache / "tiny" / "manifest.json").read_text())["prompt_tokens"]["max"]

    def no_engine(*args, **kwargs):
        raise AssertionError("an engine was built before the refusal")

    monkeypatch.setattr(qsgrpo.run, "make_engine", no_engine)
    config = load_config(overrides={"policy.preset": "tiny", "policy.cache_dir": str(toy_cache),
                                    "out_dir": str(tmp_path / "run"), "engine.max_model_len": int(longest)})
    with pytest.raises(ValueError, match="engine.max_model_len"):
        prepare_job(config)


def test_a_hard_set_smaller_than_a_mini_batch_is_said():
    """Found by review: 3 hard samples and samples_per_iteration 8 trained 3 groups an iteration
    with no word of it but the metrics' `groups`."""
    from qsgrpo.loop import minibatch

    assert len(minibatch(list(range(3)), 0, 8, 42)) == 3  # what the warning is about
    warning = small_hard_set_warning(job(**{"data.samples_per_iteration": 8}), 3)
    assert "only 3 hard samples" in warning and "samples_per_iteration = 8" in warning
    assert small_hard_set_warning(job(**{"data.samples_per_iteration": 8}), 8) is None
