"""`python -m policy build`: the cache layout, reuse (a second call is a no-op) and invalidation."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

from policy.build import PRESETS, build, cached, config_hash
from policy.sft import SFTConfig


def _mtimes(root):
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_tiny_build_layout_and_manifest(toy_cache):
    root = toy_cache / "tiny"
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["config_hash"] == config_hash(PRESETS["tiny"])
    for split, n in (("train", 256), ("val", 16), ("test", 32)):
        lines = (root / "data" / f"{split}.jsonl").read_text().splitlines()
        assert len(lines) == n == manifest["samples"][split]
    for name in ("config.json", "generation_config.json", "model.safetensors", "tokenizer.json",
                 "tokenizer_config.json", "special_tokens_map.json"):
        assert (root / "model" / name).exists(), name
    config = json.loads((root / "model" / "config.json").read_text())
    assert config["architectures"] == ["LlamaForCausalLM"] and config["hidden_size"] == 64
    assert manifest["response_tokens"]["max"] <= 300
    assert manifest["sft"]["final_loss"] < 0.5 * manifest["sft"]["first_loss"]
    # The CPU it was built on: builds on two CPUs can differ (policy.build module docstring).
    assert manifest["cpu"]["torch_capability"] == torch.backends.cpu.get_cpu_capability()
    names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
             if line.startswith("model name")] if Path("/proc/cpuinfo").exists() else []
    assert manifest["cpu"]["model"] and (not names or manifest["cpu"]["model"] == names[0])


def test_second_build_is_a_no_op(toy_cache):
    root = toy_cache / "tiny"
    before = _mtimes(root)
    started = time.perf_counter()
    result = build("tiny", toy_cache, progress=False)
    assert result.reused and time.perf_counter() - started < 5.0
    assert result.model_dir == root / "model"
    assert _mtimes(root) == before


def test_cli_reuses_the_cache(toy_cache):
    out = subprocess.run([sys.executable, "-m", "policy", "build", "--preset", "tiny", "--cache", str(toy_cache),
                          "--quiet"], capture_output=True, text=True, timeout=120, check=True)
    assert "tiny: reused" in out.stdout


def test_a_changed_preset_is_not_reused(toy_cache):
    tiny = PRESETS["tiny"]
    changed = dataclasses.replace(tiny, sft=dataclasses.replace(tiny.sft, steps=tiny.sft.steps + 1))
    assert isinstance(changed.sft, SFTConfig)
    assert config_hash(changed) != config_hash(tiny)
    assert cached(changed, toy_cache) is None
    assert cached(tiny, toy_cache) is not None


def test_an_incomplete_cache_is_not_reused(toy_cache, tmp_path):
    root = tmp_path / "tiny"
    (root / "model").mkdir(parents=True)
    manifest = json.loads((toy_cache / "tiny" / "manifest.json").read_text())
    (root / "manifest.json").write_text(json.dumps(manifest))
    assert cached(PRESETS["tiny"], tmp_path) is None  # right hash, but no weights or data


def test_the_hash_ignores_prose_but_not_code():
    from policy.build import _code_fingerprint

    base = '"""Doc."""\nX = 1  # note\n\ndef f():\n    """Say."""\n    return X\n'
    prose = '"""Other doc."""\nX = 1  # other note\n\ndef f():\n    """Other."""\n    return X\n'
    assert _code_fingerprint(base) == _code_fingerprint(prose)
    assert _code_fingerprint(base) != _code_fingerprint(base.replace("X = 1", "X = 2"))
    assert _code_fingerprint(base) != _code_fingerprint(base.replace("return X", "return -X"))


def test_the_hash_covers_every_repository_module_a_build_imports(tmp_path):
    """A package tree made here: direct, function-level, `from package import module` and transitive
    imports are followed (with the packages on their way); other libraries and unimported files are not."""
    from policy.build import hashed_sources

    files = {
        "p/__init__.py": "",
        "p/build.py": "import json\nfrom p.a import f\n\ndef g():\n    from q import c\n    import p.lazy\n",
        "p/a.py": "from r.deep import x\n\ndef f():\n    return x\n",
        "p/lazy.py": "",
        "q/__init__.py": "",
        "q/c.py": "import numpy\n",
        "r/__init__.py": "",
        "r/deep.py": "x = 1\n",
        "r/unused.py": "",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert hashed_sources(tmp_path, "p/build.py") == tuple(sorted(set(files) - {"r/unused.py"}))


def test_a_code_change_in_any_module_the_build_runs_rebuilds(tmp_path):
    """Including those outside policy/ and driving/'s data modules: the learner's log-probs SFT
    trains on (learner/model.py) and the PDMS check the generator redraws by."""
    from policy.build import REPO_ROOT, hashed_sources

    sources = hashed_sources()
    assert {"learner/model.py", "driving/metrics/pdms.py", "driving/datasets.py", "policy/sft.py",
            "policy/build.py", "driving/teacher.py"} <= set(sources)
    for rel in sources:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text((REPO_ROOT / rel).read_text())
    tiny = PRESETS["tiny"]
    base = config_hash(tiny, tmp_path)
    assert base == config_hash(tiny)
    for rel in ("learner/model.py", "driving/metrics/pdms.py"):
        original = (tmp_path / rel).read_text()
        (tmp_path / rel).write_text(original + "\n# a comment\n")
        assert config_hash(tiny, tmp_path) == base, rel  # prose: reused
        (tmp_path / rel).write_text(original + "\n_CHANGED = 1\n")
        assert config_hash(tiny, tmp_path) != base, rel  # code: rebuilt
        (tmp_path / rel).write_text(original)


QUICK_BUILD = """
import dataclasses, json, sys
from policy.build import PRESETS, build_preset
tiny = PRESETS["tiny"]
quick = dataclasses.replace(tiny, name="quick", n_train=24, n_val=4, n_test=4, generator_workers=1,
                            sft=dataclasses.replace(tiny.sft, steps=2))
print(json.dumps({"reused": build_preset(quick, sys.argv[1], progress=False).reused}))
"""


def test_builds_started_at_once_build_once(tmp_path):
    """Two processes asked for one preset in one fresh cache: one builds, the other waits and reuses
    it (policy.build.exclusive). Without the lock both built, and the last to finish replaced the
    directory the other's job was reading."""
    repo = Path(__file__).resolve().parents[2]
    procs = [subprocess.Popen([sys.executable, "-c", QUICK_BUILD, str(tmp_path)], cwd=repo, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in outs]
    assert sorted(json.loads(out.strip().splitlines()[-1])["reused"] for out, _ in outs) == [False, True]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["quick", "quick.lock"]  # no temporary directory left
