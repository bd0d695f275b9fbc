"""One command builds the whole toy policy into a cache directory: data -> tokenizer -> model -> SFT.

Layout of `<cache>/<preset>/`:
  data/{train,val,test}.jsonl   synthetic samples (driving.scenes, splits by the generator's split codes)
  model/                        the SFT policy, Hugging Face layout (safetensors + tokenizer files)
  manifest.json                 preset, config hash, sizes, token-length stats, SFT losses, wall times

Reuse: `build` returns the existing directory untouched when its manifest's `config_hash` equals the
requested preset's. The hash covers the preset's values AND the code (syntax tree, docstrings and
comments excluded) of every module a build runs: this one and each repository module it imports,
directly or through another (`hashed_sources`: the generator and the PDMS check it redraws by,
prompts, teacher, response format, tokenizer, prompting, model, the learner's log-probs SFT trains
on, SFT). A code change to any of them rebuilds, so a cached policy never silently disagrees with
the current code. A build writes into a temporary sibling directory and renames it into place at
the end, so an interrupted build leaves no half-written cache. Builds of one preset into one cache
take turns (`exclusive` on `<cache>/<preset>.lock`): two jobs started at once on a fresh cache
build it once, the second waits and reuses it. Without that, both built, and the one that finished
last deleted the other's directory, which that job was already reading.

Reproducibility: a build is bit-for-bit repeatable on one machine, not across machines: the same
preset built on another CPU came out a different policy (docs/POLICY.md, "Measured"), presumably
because torch and numpy pick kernels by the CPU's vector extensions (AVX2, AVX-512), whose float
results differ in the last bits, and 600 SFT steps amplify that. The manifest records the CPU
(`cpu`, from `cpu_identity`) so two builds can be told apart.
"""
from __future__ import annotations

import ast
import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import platform
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from policy.sft import SFTConfig
from policy.toymodel import MODEL_SIZES, ModelSize

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
BUILD_MODULE = "policy/build.py"  # where the import walk of `hashed_sources` starts
SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class Preset:
    name: str
    n_train: int
    n_val: int
    n_test: int
    data_seed: int
    vocab_size: int
    model: ModelSize
    sft: SFTConfig
    model_seed: int = 0
    generator_workers: int = 2  # processes for sample generation (the result does not depend on it)


PRESETS = {
    "tiny": Preset(name="tiny", n_train=256, n_val=16, n_test=32, data_seed=7, vocab_size=1024,
                   model=MODEL_SIZES["tiny"],
                   sft=SFTConfig(steps=200, batch_size=8, lr=5e-3, warmup_ratio=0.05, seed=42)),
    "default": Preset(name="default", n_train=4000, n_val=100, n_test=200, data_seed=1, vocab_size=2048,
                      model=MODEL_SIZES["default"],
                      sft=SFTConfig(steps=600, batch_size=16, lr=3e-3, warmup_ratio=0.05, seed=42)),
}


@dataclass
class BuildResult:
    root: Path
    model_dir: Path
    splits: dict[str, Path]
    manifest: dict[str, Any]
    reused: bool


def cpu_identity() -> dict[str, str]:
    """The CPU's model name (/proc/cpuinfo, else the platform's) and torch's kernel level on it
    ("AVX2", "AVX512", ...): what decides whether two machines' float results agree bit for bit."""
    model = ""
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    return {"model": model or platform.processor() or platform.machine(),
            "torch_capability": torch.backends.cpu.get_cpu_capability()}


def _code_fingerprint(source: str | ast.Module) -> bytes:
    """The module's syntax tree without docstrings (comments never reach it): edits to prose don't rebuild.
    A parsed tree is stripped in place."""
    tree = ast.parse(source) if isinstance(source, str) else source
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree).encode()


def _module_file(root: Path, name: str) -> Path | None:
    """The file under `root` that `import name` runs (a module or a package's __init__), else None."""
    base = root.joinpath(*name.split("."))
    return next((p for p in (base.with_suffix(".py"), base / "__init__.py") if p.is_file()), None)


def hashed_sources(root: Path = REPO_ROOT, start: str = BUILD_MODULE) -> tuple[str, ...]:
    """`start` and every module under `root` it imports, directly or through another: the absolute
    imports anywhere in a module (function-level ones included), with the packages on their way
    (`import a.b` runs a/__init__.py). Paths relative to `root`, sorted; other libraries are skipped."""
    return tuple(sorted(_parsed_sources(root, start)))


def _parsed_sources(root: Path, start: str) -> dict[str, ast.Module]:
    """`hashed_sources` with each module's syntax tree (each file is parsed once)."""
    trees: dict[Path, ast.Module] = {}
    todo = [root / start]
    while todo:
        path = todo.pop()
        if path in trees:
            continue
        trees[path] = ast.parse(path.read_text())
        for node in ast.walk(trees[path]):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [f"{node.module}.{a.name}" for a in node.names]  # `from a import b`: b may be a module
            else:
                continue
            for name in names:
                parts = name.split(".")
                todo += [f for i in range(1, len(parts) + 1) if (f := _module_file(root, ".".join(parts[:i])))]
    return {p.relative_to(root).as_posix(): tree for p, tree in trees.items()}


def config_hash(preset: Preset, root: Path = REPO_ROOT) -> str:
    """sha256 of the preset's values and the code of `hashed_sources(root)`."""
    h = hashlib.sha256(json.dumps(dataclasses.asdict(preset), sort_keys=True).encode())
    for rel, tree in sorted(_parsed_sources(root, BUILD_MODULE).items()):
        h.update(rel.encode() + b"\0" + _code_fingerprint(tree) + b"\0")
    return h.hexdigest()


def _result(root: Path, manifest: dict[str, Any], reused: bool) -> BuildResult:
    return BuildResult(root=root, model_dir=root / "model",
                       splits={s: root / "data" / f"{s}.jsonl" for s in SPLIT_NAMES},
                       manifest=manifest, reused=reused)


def cached(preset: Preset, cache_dir: str | Path) -> BuildResult | None:
    """The existing build of `preset` under `cache_dir` if its hash matches and its files exist."""
    root = Path(cache_dir) / preset.name
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    result = _result(root, manifest, reused=True)
    complete = (result.model_dir / "model.safetensors").exists() and all(p.exists() for p in result.splits.values())
    return result if complete and manifest.get("config_hash") == config_hash(preset) else None


def build(preset_name: str, cache_dir: str | Path, force: bool = False, progress: bool = True,
          threads: int | None = 1) -> BuildResult:
    """Build (or reuse) the toy policy of preset `preset_name` under `cache_dir`.

    `threads`: torch intra-op threads while training (None: leave torch's setting). The default is 1:
    on this shared 2-core machine two OpenMP threads ran SFT several times SLOWER than one whenever
    other processes competed for the cores (docs/POLICY.md); the thread count is not part of the hash.
    """
    if preset_name not in PRESETS:
        raise ValueError(f"unknown preset {preset_name!r}; expected one of {sorted(PRESETS)}")
    return build_preset(PRESETS[preset_name], cache_dir, force, progress, threads)


def build_preset(preset: Preset, cache_dir: str | Path, force: bool = False, progress: bool = True,
                 threads: int | None = 1) -> BuildResult:
    """`build` for a Preset value (e.g. a variant made with dataclasses.replace)."""
    if not force and (hit := cached(preset, cache_dir)) is not None:
        return hit
    root = Path(cache_dir) / preset.name
    with exclusive(root.with_name(f"{root.name}.lock"), f"the toy policy {preset.name!r} in {cache_dir}"):
        if not force and (hit := cached(preset, cache_dir)) is not None:  # built while this one waited
            return hit
        log.info("building the toy policy %r into %s (once: later calls reuse it; the default preset takes "
                 "about 12 min on one CPU thread)", preset.name, root)
        tmp = root.with_name(f"{root.name}.building-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        previous = torch.get_num_threads()
        try:
            if threads:
                torch.set_num_threads(threads)
            manifest = _build_into(preset, tmp, progress)
        finally:
            torch.set_num_threads(previous)
        shutil.rmtree(root, ignore_errors=True)
        tmp.rename(root)
    return _result(root, manifest, reused=False)


@contextmanager
def exclusive(lock_file: Path, what: str) -> Iterator[None]:
    """Hold an exclusive lock on `lock_file` (created if missing) for the duration: one process at
    a time writes `what` into a shared cache; the others wait here, then find it written. The
    operating system releases the lock when its holder exits, however it exits (flock, POSIX)."""
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_file, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("waiting for another process writing %s (%s)", what, lock_file)
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def length_stats(lengths: list[int]) -> dict[str, float]:
    a = np.asarray(lengths, dtype=float)
    return {"min": float(a.min()), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def _write_data(preset: Preset, root: Path) -> dict[str, list]:
    from driving.datasets import write_jsonl
    from driving.scenes import generate_samples

    counts = {"train": preset.n_train, "val": preset.n_val, "test": preset.n_test}
    splits = {s: generate_samples(n, preset.data_seed, split=s, workers=preset.generator_workers)
              for s, n in counts.items()}
    (root / "data").mkdir()
    for s, samples in splits.items():
        write_jsonl(root / "data" / f"{s}.jsonl", samples)
    return splits


def _tokenize(preset: Preset, train: list, work_dir: Path):
    """Train the tokenizer on the train split's prompts + teacher responses; (tokenizer, SFT examples)."""
    from driving.prompts import render_prompt
    from driving.teacher import teacher_response
    from policy.prompting import encode_prompt, encode_response
    from policy.tokenizer import load_tokenizer, save_tokenizer, train_tokenizer

    responses = [teacher_response(x) for x in train]
    save_tokenizer(train_tokenizer([render_prompt(x) for x in train] + responses, preset.vocab_size), work_dir)
    tokenizer = load_tokenizer(work_dir)
    examples = [(encode_prompt(tokenizer, x), encode_response(tokenizer, r)) for x, r in zip(train, responses)]
    return tokenizer, examples


def _build_into(preset: Preset, root: Path, progress: bool) -> dict[str, Any]:
    from policy.sft import train_sft
    from policy.tokenizer import special_ids
    from policy.toymodel import count_parameters, init_model, make_config, save_model

    timings: dict[str, float] = {}
    started = time.perf_counter()
    splits = _write_data(preset, root)
    timings["data_s"] = time.perf_counter() - started
    t = time.perf_counter()
    tokenizer, examples = _tokenize(preset, splits["train"], root / "tokenizer")
    timings["tokenizer_s"] = time.perf_counter() - t
    t = time.perf_counter()
    ids = special_ids(tokenizer)
    model = init_model(make_config(preset.model, len(tokenizer), ids["bos"], ids["eos"], ids["pad"]),
                       preset.model_seed)
    result = train_sft(model, examples, preset.sft, ids["pad"], progress=progress)
    save_model(model, tokenizer, root / "model")
    shutil.rmtree(root / "tokenizer")
    timings["sft_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - started
    manifest = {
        "preset": preset.name,
        "config_hash": config_hash(preset),
        "config": dataclasses.asdict(preset),
        "vocab_size": len(tokenizer),
        "parameters": count_parameters(model),
        "samples": {s: len(v) for s, v in splits.items()},
        "prompt_tokens": length_stats([len(p) for p, _ in examples]),
        "response_tokens": length_stats([len(r) for _, r in examples]),
        "sft": {"first_loss": result.losses[0], "final_loss": float(np.mean(result.losses[-10:])),
                "losses_every_10": result.losses[::10], "tokens_seen": result.tokens_seen},
        "timings": timings,
        "torch_threads": torch.get_num_threads(),
        "cpu": cpu_identity(),
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
