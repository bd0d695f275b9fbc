"""Greedy evaluation and hard-sample selection (SPEC 7), through the CLI and against recomputation."""
from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from driving.datasets import load_jsonl
from driving.metrics.pdms import pdm_score
from driving.response import parse_response
from driving.rewards import total_reward
from policy.evaluate import greedy_responses, is_hard, summarize
from policy.tokenizer import load_tokenizer

N = 6


def _cli(*args) -> str:
    return subprocess.run([sys.executable, "-m", "policy", *args], capture_output=True, text=True,
                          timeout=400, check=True).stdout


def _cli_runs(*commands: list[str]) -> list[str]:
    """`_cli` for each command at once (each one's engine decodes on one thread, so two take the
    time of one on this 2-core machine); their stdouts, in order."""
    with ThreadPoolExecutor(len(commands)) as pool:
        return list(pool.map(lambda args: _cli(*args), commands))


@pytest.fixture(scope="module")
def cli(toy_cache, toy_model_dir, tmp_path_factory):
    """`policy evaluate` and `policy select-hard` (with its report) on the first N held-out samples."""
    out = tmp_path_factory.mktemp("eval")
    split = toy_cache / "tiny" / "data" / "test.jsonl"
    common = ["--model", str(toy_model_dir), "--split", str(split), "--benchmark", "navsim", "--limit", str(N)]
    printed = _cli_runs(["evaluate", *common, "--out", str(out / "metrics.json")],
                        ["select-hard", *common, "--out", str(out / "hard.jsonl"), "--pdms-threshold", "0.9",
                         "--report", str(out / "report.json")])
    return out, printed, load_jsonl(split)[:N]


@pytest.fixture(scope="module")
def evaluated(cli):
    out, printed, samples = cli
    return json.loads((out / "metrics.json").read_text()), printed[0], samples


def _l2(poses, expert, points):
    d = np.hypot(*(np.asarray(poses)[:points, :2] - np.asarray(expert)[:points, :2]).T)
    return float(d.mean())


def test_evaluate_json_matches_a_recomputation(evaluated):
    payload, printed, samples = evaluated
    records, metrics = payload["per_sample"], payload["metrics"]
    assert payload["run"]["decoding"] == {"temperature": 0.0, "top_p": 1.0, "n": 1, "max_tokens": 384}
    assert [r["sample_id"] for r in records] == [s.sample_id for s in samples]
    valid = []
    for record, sample in zip(records, samples):
        parsed = parse_response(record["response"])
        assert record["valid"] == parsed.ok
        assert record["reward"] == pytest.approx(total_reward(record["response"], sample, "navsim"))
        if parsed.ok:
            valid.append(record)
            for h in (1, 2, 3):  # ST-P3 L2 at h s: mean over the first 2h points, recomputed here
                assert record[f"l2_{h}s"] == pytest.approx(_l2(parsed.poses, sample.expert, 2 * h))
            assert record["pdms"] == pytest.approx(pdm_score(parsed.poses, sample.scene).score)
    assert valid, "no valid response to check"
    assert metrics["n"] == N and metrics["n_valid"] == len(valid)
    assert metrics["format_valid_rate"] == pytest.approx(len(valid) / N)
    assert metrics["reward_mean"] == pytest.approx(np.mean([r["reward"] for r in records]))
    assert metrics["l2_3s"] == pytest.approx(np.mean([r["l2_3s"] for r in valid]))
    assert metrics["l2_avg"] == pytest.approx(np.mean([metrics[f"l2_{h}s"] for h in (1, 2, 3)]))
    assert metrics["pdms"] == pytest.approx(np.mean([r["pdms"] for r in valid]))
    for key in ("col_1s", "col_avg", "nc", "dac", "ep", "ttc", "comfort", "pdms_invalid_zero"):
        assert metrics[key] is not None
    assert "format_valid_rate=" in printed and "pdms=" in printed


def test_evaluation_is_greedy(evaluated, toy_engine, toy_model_dir):
    """The CLI's responses are greedy: they begin with the argmax continuation that plain transformers
    forwards give (computed without vLLM), and equal the in-process engine's temperature-0 ones."""
    from learner.model import load_policy
    from policy.prompting import encode_prompt
    from tests.actor.test_vllm_engine import hf_greedy

    payload, _, samples = evaluated
    tokenizer = load_tokenizer(toy_model_dir)
    model = load_policy(toy_model_dir)
    for sample, record in zip(samples[:2], payload["per_sample"][:2]):
        ids, _ = hf_greedy(model, encode_prompt(tokenizer, sample), 24, tokenizer.eos_token_id)
        expected = tokenizer.decode(ids, skip_special_tokens=False)
        assert len(expected) > 20 and record["response"].startswith(expected), (expected, record["response"][:80])
    again = greedy_responses(toy_engine, tokenizer, samples)
    assert again == [r["response"] for r in payload["per_sample"]]


def test_select_hard_writes_the_hard_subset(cli, evaluated):
    out, printed, _ = cli
    records = json.loads((out / "report.json").read_text())["per_sample"]
    assert [r["response"] for r in records] == [r["response"] for r in evaluated[0]["per_sample"]]
    expected = [r["sample_id"] for r in records if not r["valid"] or r["pdms"] < 0.9]
    hard = load_jsonl(out / "hard.jsonl")
    assert [s.sample_id for s in hard] == expected
    by_id = {s.sample_id: s for s in evaluated[2]}
    assert all(s.to_dict() == by_id[s.sample_id].to_dict() for s in hard)
    assert f"{len(expected)} of {N} samples are hard" in printed[1]


def test_hard_rules_follow_spec_7():
    ok = {"valid": True, "l2_3s": 0.5, "pdms": 0.8}
    assert not is_hard(ok, "nuscenes") and not is_hard(ok, "navsim")  # thresholds are strict
    assert is_hard({**ok, "l2_3s": 0.51}, "nuscenes") and not is_hard({**ok, "l2_3s": 0.51}, "navsim")
    assert is_hard({**ok, "pdms": 0.79}, "navsim") and not is_hard({**ok, "pdms": 0.79}, "nuscenes")
    assert is_hard({**ok, "l2_3s": 0.3}, "nuscenes", l2_threshold=0.2)
    assert is_hard({"valid": False}, "navsim") and is_hard({"valid": False}, "nuscenes")
    with pytest.raises(ValueError):
        is_hard(ok, "carla")


def test_a_record_holds_each_metric_under_its_name():
    """score_response on a hand-made sample: a cone 25 m ahead, which the response drives into
    (the expert passes it in the left lane), so every part differs from the others: PDMS parts NC
    0.5, DAC 1, EP 0.5, TTC 0, C 1, and an open-loop collision at 2.5 s only (1 of 6 steps at 3 s)."""
    from driving.metrics.openloop import open_loop
    from driving.response import format_response
    from policy.evaluate import score_response
    from tests.driving.handmade import parked, road_scene, sample_for, straight_poses

    cone = parked("cone", 25.0, 0.0, kind="static", length=0.5, width=0.5)
    sample = sample_for(road_scene([cone]), straight_poses(10.0, y=3.5))
    poses = straight_poses(10.0)
    record = score_response(format_response(["Plan: keep lane."], "Keep lane.", poses), sample, "navsim")
    pdm, loop = pdm_score(poses, sample.scene), open_loop(poses, sample)
    assert (pdm.nc, pdm.dac, pdm.ttc, pdm.comfort) == (0.5, 1.0, 0.0, 1.0)  # the parts are told apart
    assert {k: record[k] for k in ("nc", "dac", "ep", "ttc", "comfort", "pdms")} == {
        "nc": pdm.nc, "dac": pdm.dac, "ep": pdm.ep, "ttc": pdm.ttc, "comfort": pdm.comfort, "pdms": pdm.score}
    assert [record[f"l2_{h}s"] for h in (1, 2, 3)] == pytest.approx([3.5] * 3)
    assert [record[f"col_{h}s"] for h in (1, 2, 3)] == pytest.approx([0.0, 0.0, 100 / 6])  # in percent
    assert loop.collision[3] == pytest.approx(1 / 6)


def test_summary_by_hand():
    base = {"col_1s": 0.0, "col_2s": 0.0, "col_3s": 50.0, "nc": 1.0, "dac": 1.0, "ep": 0.5, "ttc": 1.0,
            "comfort": 1.0}
    records = [
        {**base, "valid": True, "reward": 2.0, "l2_1s": 0.2, "l2_2s": 0.4, "l2_3s": 0.6, "pdms": 0.9},
        {**base, "valid": True, "reward": 1.0, "l2_1s": 0.4, "l2_2s": 0.8, "l2_3s": 1.2, "pdms": 0.5},
        {"valid": False, "reward": 0.0},
    ]
    s = summarize(records)
    assert (s["n"], s["n_valid"]) == (3, 2)
    assert s["format_valid_rate"] == pytest.approx(2 / 3) and s["reward_mean"] == pytest.approx(1.0)
    assert s["l2_3s"] == pytest.approx(0.9) and s["l2_avg"] == pytest.approx((0.3 + 0.6 + 0.9) / 3)
    assert s["col_avg"] == pytest.approx(50.0 / 3) and s["pdms"] == pytest.approx(0.7)
    assert s["pdms_invalid_zero"] == pytest.approx(1.4 / 3)


def test_render_replaces_only_the_marked_block():
    from policy.evaluate import MARKDOWN_BEGIN, MARKDOWN_END, format_markdown, render_into

    metrics = summarize([{"valid": True, "reward": 2.0, "l2_1s": 0.25, "l2_2s": 0.5, "l2_3s": 0.75,
                          "col_1s": 0.0, "col_2s": 0.0, "col_3s": 0.0, "nc": 1.0, "dac": 1.0, "ep": 1.0,
                          "ttc": 1.0, "comfort": 1.0, "pdms": 1.0}])
    payload = {"run": {"model": "m", "split": "s", "benchmark": "navsim"}, "metrics": metrics}
    doc = f"intro\n{MARKDOWN_BEGIN}\nstale\n{MARKDOWN_END}\noutro\n"
    once = render_into(doc, payload)
    assert "stale" not in once and once.startswith("intro\n") and once.endswith(f"{MARKDOWN_END}\noutro\n")
    assert "| 100.0% | 2.000 | 0.250 | 0.500 | 0.750 | 0.500 |" in once
    assert render_into(once, payload) == once == doc.replace("stale", format_markdown(payload))
    with pytest.raises(ValueError):
        render_into("no markers", payload)


def test_render_reads_a_pipe(tmp_path):
    """`--eval /dev/stdin` is a file to read, not a directory (a review of the input checks)."""
    payload = {"run": {"model": "m", "split": "s", "benchmark": "navsim"},
               "metrics": summarize([{"valid": False, "reward": 0.0}])}
    done = subprocess.run([sys.executable, "-m", "policy", "render", "--eval", "/dev/stdin"], input=json.dumps(payload),
                          capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(Path(__file__).resolve().parents[2]), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0 and "|" in done.stdout, done.stderr


@pytest.mark.parametrize("args, expected", [
    (["render", "--eval", "nothere.json"], "argument --eval: nothere.json is not an existing file"),
    (["render", "--eval", "list.json"], "not a JSON file written by `evaluate`"),
    (["render", "--eval", "bad.json"], "cannot read it as JSON"),
    (["evaluate", "--model", ".", "--split", "nothere.jsonl", "--benchmark", "navsim", "--out", "o.json"],
     "argument --split: nothere.jsonl is not an existing file"),
    (["select-hard", "--model", "nodir", "--split", "list.json", "--benchmark", "navsim", "--out", "h.jsonl"],
     "argument --model: nodir is not an existing directory"),
])
def test_a_bad_input_file_is_one_error_line_and_exit_2(tmp_path, monkeypatch, capsys, args, expected):
    """Found by review: each of these was a traceback (FileNotFoundError, TypeError). In this process
    (`policy.__main__.main`, argparse's errors are SystemExit(2)); `test_render_reads_a_pipe` runs
    the command itself."""
    from policy.__main__ import main

    (tmp_path / "list.json").write_text("[]")
    (tmp_path / "bad.json").write_text("{")
    monkeypatch.chdir(tmp_path)
    try:
        code = main(args)
    except SystemExit as exit_:
        code = exit_.code
    assert code == 2 and expected in capsys.readouterr().err
