"""`qsgrpo config`: a bad config file or override is one line naming the problem and exit 2, not a traceback."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def qsgrpo_config(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qsgrpo.cli", "config", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


@pytest.mark.parametrize("yaml_text, sets, expected", [
    ("search: 5\n", ["search.k=3"], "cannot set search.k: search is 5, not a section"),
    ("search: {k: [1\n", [], "while parsing"),                       # YAML syntax error
    ("- 1\n", [], "expected a mapping at the top level"),
    ("search: {k: 0}\n", [], "config error at search.k:"),             # a field's bound
])
def test_bad_files_and_overrides_are_one_error_line(tmp_path, yaml_text, sets, expected):
    (tmp_path / "job.yaml").write_text(yaml_text)
    done = qsgrpo_config("--config", "job.yaml", *[a for s in sets for a in ("--set", s)], cwd=tmp_path)
    assert done.returncode == 2 and expected in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_a_missing_file_is_named(tmp_path):
    done = qsgrpo_config("--config", "nowhere.yaml", cwd=tmp_path)
    assert done.returncode == 2 and "nowhere.yaml" in done.stderr and "Traceback" not in done.stderr


def test_a_good_file_with_overrides_prints_the_resolved_config(tmp_path):
    (tmp_path / "job.yaml").write_text("search: {k: 4}\nmode: grpo\n")
    done = qsgrpo_config("--config", "job.yaml", "--set", "search.b=3", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert all(s in done.stdout for s in ('"k": 4', '"b": 3', '"mode": "grpo"'))


def test_overrides_of_text_fields_keep_text_that_yaml_would_read_as_a_number_or_a_boolean(tmp_path):
    done = qsgrpo_config("--set", "name=2024", "--set", "buffer.namespace=0042", "--set", "out_dir=on",
                         "--set", "policy.model_path=null", "--set", "search.k=4", "--set", "evaluate=off", cwd=tmp_path)
    assert done.returncode == 0, done.stderr  # before: "config error at name: Input should be a valid string"
    for text in ('"name": "2024"', '"namespace": "0042"', '"out_dir": "on"', '"model_path": null', '"k": 4',
                 '"evaluate": false'):
        assert text in done.stdout, text


def test_overrides_of_text_fields_keep_a_hash_and_what_follows_it(tmp_path):
    """YAML reads ` #...` as a comment: `--set out_dir="runs/exp #3"` became `runs/exp`, another
    run's directory, whose checkpoints and metrics a fresh `qsgrpo train` then deleted."""
    done = qsgrpo_config("--set", "out_dir=runs/exp #3", "--set", "buffer.namespace='quoted' ", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert '"out_dir": "runs/exp #3"' in done.stdout and '"namespace": "quoted"' in done.stdout
    refused = qsgrpo_config("--set", "name=run #2", cwd=tmp_path)  # before: `run`, which the name pattern took
    assert refused.returncode == 2 and "config error at name:" in refused.stderr, refused.stderr
