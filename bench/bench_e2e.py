"""End to end: seconds per iteration of `qs_grpo` and of `grpo` on the toy config, side by side (issue 6).

Each job is the real command, `python -m qsgrpo.cli train --set ...`, in its own process (one
in-process vLLM engine per job, freed when it exits), on the toy config (JobConfig defaults:
8 hard samples per iteration, K = 6, B = 8, D = 5, G = 8) with `--iterations` iterations and no
evaluation; the modes alternate `--repeats` times (grpo, qs_grpo, grpo, ...), so both see the
same machine load. From each job's metrics.jsonl: seconds per iteration (mean and median of the
iterations after the first, which carries first-call costs), generated tokens per iteration, and
the mean phase split (rollout, log-probs, update, weight push). Reported: the qs_grpo / grpo ratios
of seconds and of generated tokens per iteration, and seconds per 1k generated tokens.
The toy policy and its hard subset are pinned before the first job (bench.common.pinned_policy),
so every job trains the same policy on the same samples.

Prints a table and writes JSON (default bench/results/e2e.json, shape in bench/common.py).
Usage: python bench/bench_e2e.py [--preset default] [--iterations 4] [--repeats 1] [--set key=value ...]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import Run, format_table, machine_line, pinned_overrides, pinned_policy, ratio, set_threads  # noqa: E402

MODES = ("grpo", "qs_grpo")
PHASE_KEYS = ("time_rollout", "time_logprobs", "time_update", "time_weight_push")


def train_command(overrides: dict) -> list[str]:
    """The `qsgrpo train` command line for a dict of JobConfig overrides (dotted keys)."""
    args = [sys.executable, "-m", "qsgrpo.cli", "train"]
    for key, value in overrides.items():
        args += ["--set", f"{key}={json.dumps(value) if not isinstance(value, str) else value}"]
    return args


def read_metrics(out_dir: str | Path) -> list[dict]:
    return [json.loads(line) for line in (Path(out_dir) / "metrics.jsonl").read_text().splitlines() if line]


def per_iteration(rows: list[dict]) -> dict:
    """Seconds and tokens per iteration over the iterations after the first (all, if there is one)."""
    later = rows[1:] or rows
    seconds = [r["time_iteration"] for r in later]
    tokens = [r["tokens_generated"] for r in later]
    return {"iterations": len(rows), "first_iteration_s": rows[0]["time_iteration"],
            "seconds_mean": statistics.mean(seconds), "seconds_median": statistics.median(seconds),
            "tokens_mean": statistics.mean(tokens),
            "seconds_per_1k_tokens": 1000 * ratio(sum(seconds), sum(tokens)) if sum(tokens) else None,
            "phases_mean": {k: statistics.mean(r[k] for r in later) for k in PHASE_KEYS},
            "reward_mean": statistics.mean(r["reward_mean"] for r in rows)}


def compare(results: dict[str, list[dict]]) -> dict:
    """qs_grpo / grpo ratios of seconds and tokens per iteration (medians over repeats)."""
    med = {m: {k: statistics.median(r[k] for r in results[m]) for k in ("seconds_mean", "tokens_mean")}
           for m in MODES}
    return {"seconds_ratio_qs_over_grpo": ratio(med["qs_grpo"]["seconds_mean"], med["grpo"]["seconds_mean"]),
            "tokens_ratio_qs_over_grpo": ratio(med["qs_grpo"]["tokens_mean"], med["grpo"]["tokens_mean"]),
            "medians": med}


def run_job(overrides: dict, log_path: Path, threads: int) -> float:
    """Run one job to completion; its wall seconds. Raises with the log's tail if it fails."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    with log_path.open("w") as log:
        code = subprocess.run(train_command(overrides), cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    if code != 0:
        tail = log_path.read_text()[-3000:]
        raise RuntimeError(f"job failed with exit code {code}; log {log_path}:\n{tail}")
    return time.perf_counter() - started


def pin(args, extra: dict, work: Path) -> dict:
    """The toy policy and its hard subset, pinned before any job starts (bench.common.pinned_policy)."""
    from qsgrpo.config import load_config

    base = {"policy.preset": args.preset, "out_dir": str(work / "pin"), **extra}
    if args.cache_dir:
        base["policy.cache_dir"] = args.cache_dir
    set_threads(args.threads)
    return pinned_policy(load_config(overrides=base), work / "hard.jsonl")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--cache-dir", help="toy policy cache (default: JobConfig's policy.cache_dir)")
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=1, help="alternating (grpo, qs_grpo) pairs")
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of each job")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more JobConfig overrides")
    parser.add_argument("--work-dir", help="where the jobs write (default: a temporary directory)")
    parser.add_argument("--out", help="JSON path (default bench/results/e2e.json)")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    from qsgrpo.cli import parse_overrides_or_exit

    args = parse_args(argv)
    extra = parse_overrides_or_exit(args.set, "bench/bench_e2e.py")
    run = Run("e2e", {**vars(args), "overrides": extra})
    results: dict[str, list[dict]] = {m: [] for m in MODES}
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as tmp:
        work = Path(args.work_dir or tmp)
        work.mkdir(parents=True, exist_ok=True)
        pinned = pin(args, extra, work)
        for rep in range(args.repeats):
            for mode in MODES:
                out = work / f"{mode}-{rep}"
                overrides = {"policy.preset": args.preset, "mode": mode, "iterations": args.iterations,
                             "evaluate": False, "out_dir": str(out), "name": f"bench-e2e-{mode}-{rep}",
                             "checkpoint_every": 10_000, **extra, **pinned_overrides(pinned)}
                out.mkdir(parents=True, exist_ok=True)
                wall = run_job(overrides, work / f"{mode}-{rep}.log", args.threads)
                results[mode].append({**per_iteration(read_metrics(out)), "job_wall_s": wall, "repeat": rep})
                print(f"{mode} repeat {rep}: {results[mode][-1]['seconds_mean']:.1f} s/iteration, job {wall:.0f} s",
                      flush=True)
    payload_results = {"runs": results, "comparison": compare(results)}
    path = run.finish(payload_results, [], args.out)
    print(report(run.payload(payload_results)))
    print(f"wrote {path}")


def report(payload: dict) -> str:
    r = payload["results"]
    rows = []
    for mode in MODES:
        for x in r["runs"][mode]:
            p = x["phases_mean"]
            rows.append([mode, x["repeat"], x["seconds_mean"], x["seconds_median"], x["first_iteration_s"],
                         x["tokens_mean"], x["seconds_per_1k_tokens"], p["time_rollout"], p["time_logprobs"],
                         p["time_update"], p["time_weight_push"]])
    text = format_table(["mode", "rep", "s/it mean", "s/it median", "first it s", "tokens/it", "s per 1k tok",
                         "rollout", "logprobs", "update", "push"], rows)
    c = r["comparison"]
    text += (f"\nqs_grpo / grpo: {c['seconds_ratio_qs_over_grpo']:.2f}x seconds per iteration, "
             f"{c['tokens_ratio_qs_over_grpo']:.2f}x generated tokens per iteration")
    return text + "\n" + machine_line(payload["machine"])


if __name__ == "__main__":
    main()
