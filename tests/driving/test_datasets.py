"""JSONL datasets: write/read/stream, validation errors, and the generate/stats CLI (subprocess)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from driving.datasets import iter_jsonl, load_jsonl, write_jsonl
from driving.scenes import generate_samples
from driving.schema import SchemaError

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def samples():
    return generate_samples(12, 4)


def test_write_then_load_round_trips(tmp_path, samples):
    path = tmp_path / "s.jsonl"
    assert write_jsonl(path, samples) == 12
    lines = path.read_text().splitlines()
    assert len(lines) == 12 and all(json.loads(line)["sample_id"] == s.sample_id for line, s in zip(lines, samples))
    assert load_jsonl(path) == samples
    assert write_jsonl(path, samples[:2], append=True) == 2
    assert len(load_jsonl(path)) == 14


def test_a_write_replaces_the_file_unless_it_appends_and_blank_lines_are_skipped(tmp_path, samples):
    path = tmp_path / "s.jsonl"
    write_jsonl(path, samples)
    assert write_jsonl(path, samples[:3]) == 3 and load_jsonl(path) == samples[:3]  # append=False overwrites
    lines = path.read_text().splitlines()
    path.write_text(lines[0] + "\n\n   \n" + lines[1] + "\n")
    assert [s.sample_id for s in load_jsonl(path)] == [samples[0].sample_id, samples[1].sample_id]


def test_splits_are_written_in_chunks_that_continue_the_stream(tmp_path, monkeypatch):
    import driving.datasets as datasets
    from driving.schema import SCHEMA_VERSION

    monkeypatch.setattr(datasets, "CHUNK", 7)  # 20 samples: chunks of 7, 7 and 6
    paths = datasets.write_splits(tmp_path, 20, 2, 1, seed=5)
    assert load_jsonl(paths["train"]) == generate_samples(20, 5, split="train")
    assert [len(load_jsonl(paths[k])) for k in ("val", "test")] == [2, 1]
    manifest = json.loads(paths["manifest"].read_text())
    assert manifest == {"schema_version": SCHEMA_VERSION, "generator": "driving.scenes", "seed": 5,
                        "counts": {"train": 20, "val": 2, "test": 1}}


def test_iter_streams_and_reports_the_bad_line_and_field(tmp_path, samples):
    path = tmp_path / "bad.jsonl"
    write_jsonl(path, samples[:3])
    records = [json.loads(line) for line in path.read_text().splitlines()]
    del records[2]["input"]["nav_command"]
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n\n")
    stream = iter_jsonl(path)
    assert next(stream).sample_id == samples[0].sample_id  # streams: the good lines come first
    assert next(stream).sample_id == samples[1].sample_id
    with pytest.raises(SchemaError) as err:
        next(stream)
    assert err.value.field == "input.nav_command" and f"{path}:3" in str(err.value)


def test_an_integer_beyond_any_float_is_a_schema_error_naming_the_field(tmp_path, samples):
    path = tmp_path / "huge.jsonl"
    write_jsonl(path, samples[:1])
    record = json.loads(path.read_text())
    record["scene"]["reference_progress"] = 10**400  # valid JSON; float() of it overflows
    path.write_text(json.dumps(record) + "\n")
    with pytest.raises(SchemaError) as err:  # was OverflowError: int too large to convert to float
        load_jsonl(path)
    assert err.value.field == "scene.reference_progress" and f"{path}:1" in str(err.value)


def test_invalid_json_names_the_line(tmp_path, samples):
    path = tmp_path / "broken.jsonl"
    write_jsonl(path, samples[:1])
    with open(path, "a") as fh:
        fh.write('{"sample_id": \n')
    with pytest.raises(SchemaError, match=r"invalid JSON .*broken.jsonl:2"):
        load_jsonl(path)


def _run(*args):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300, check=True)


def test_cli_writes_splits_and_prints_statistics(tmp_path):
    out = tmp_path / "data"
    _run("driving.cli", "generate", "--out", str(out), "--n-train", "40", "--n-val", "6", "--n-test", "5",
         "--seed", "9", "--workers", "1")
    train, val, test = (load_jsonl(out / f"{name}.jsonl") for name in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (40, 6, 5)
    assert [s.sample_id for s in val] == [f"val-9-{i:06d}" for i in range(6)]
    ids = {s.sample_id for s in train + val + test}
    assert len(ids) == 51
    same = generate_samples(6, 9, split="val")
    expected = [json.dumps(s.to_dict(), separators=(",", ":")) for s in same]
    assert expected == (out / "val.jsonl").read_text().splitlines()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"] == {"train": 40, "val": 6, "test": 5} and manifest["seed"] == 9

    stats = _run("driving", "stats", str(out / "train.jsonl"), "--json")  # python -m driving works too
    data = json.loads(stats.stdout)
    assert data["n"] == 40 and sum(data["lengths"].values()) == 40
    assert data["units"]["plan"] == data["units"]["motion"] == 40
    assert sum(data["scenarios"].values()) == 40
    table = _run("driving.cli", "stats", str(out / "train.jsonl")).stdout
    assert "| 2 steps | 3 steps | 4 steps | 5 steps |" in table and "counterfactual" in table
