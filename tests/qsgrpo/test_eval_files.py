"""A run's JSON files are plain JSON even where a metric overflows the float range.

Found by review: the parser accepts any finite number, so an answer with poses near 1e308 is
well formed; its L2 overflows to inf, the held-out mean with it, and `eval_before.json` was written
with `Infinity`, which strict JSON parsers (jq, JavaScript, Go) refuse. The evaluation itself is
real (`policy.evaluate` scoring with driving's functions); only the policy's responses are given.
"""
from __future__ import annotations

import json
import math

import pytest

from driving.metrics.pdms import pdm_score
from driving.response import format_response, parse_response
from driving.scenes import generate_samples
from driving.teacher import meta_action, teacher_response, teacher_steps
from qsgrpo import jsondata
from qsgrpo.config import load_config


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"not plain JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_an_overflowing_l2_is_written_as_null_and_the_file_stays_plain_json(tmp_path, monkeypatch):
    import policy.evaluate
    import qsgrpo.run as run
    from driving.datasets import write_jsonl

    samples = generate_samples(4, seed=3)
    data = tmp_path / "data"
    data.mkdir()
    write_jsonl(data / "test.jsonl", samples)
    huge = format_response(teacher_steps(samples[1]), meta_action(samples[1]), [[1.7e308, 0.0, 0.0]] * 8)
    texts = [teacher_response(samples[0]), huge, teacher_response(samples[2]), teacher_response(samples[3])]
    monkeypatch.setattr(policy.evaluate, "greedy_responses", lambda engine, tokenizer, xs, *a: texts[: len(xs)])
    job = load_config(overrides={"out_dir": str(tmp_path / "run"), "eval_samples": 4})
    (tmp_path / "run").mkdir()

    result = run.evaluate_sets(job, None, None, data, "before")

    held_out = result["held_out"]
    assert held_out["n_valid"] == 4  # well formed: the answer's numbers are finite
    assert math.isinf(held_out["l2_3s"]) and math.isinf(held_out["l2_avg"])  # in memory the float stays
    expert_pdms = [pdm_score(parse_response(texts[i]).poses, samples[i].scene).score for i in (0, 2, 3)]
    assert held_out["pdms"] == pytest.approx((sum(expert_pdms) + 0.0) / 4)  # the PDM scorer's 1e4 guard: 0
    written = _strict((tmp_path / "run" / "eval_before.json").read_text())
    assert written["held_out"]["l2_3s"] is None and written["held_out"]["l2_avg"] is None
    assert written["held_out"]["pdms"] == held_out["pdms"] and written["held_out"]["n_valid"] == 4


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_dumps_writes_non_finite_numbers_as_null_and_keeps_the_rest(value):
    import numpy as np
    import torch

    data = {"a": value, "b": [1.5, value, np.float32(2.5)], "c": {"d": torch.tensor(3.0), "e": "text"},
            4: (1, value, np.int64(2))}
    assert _strict(jsondata.dumps(data)) == {"a": None, "b": [1.5, None, 2.5], "c": {"d": 3.0, "e": "text"},
                                             "4": [1, None, 2]}  # a tuple's items are converted as a list's
    with pytest.raises(ValueError):
        json.dumps(value, allow_nan=False)  # what the plain call would refuse, so the mapping is what helps
