"""Scoring throughput on one core: PDMS-scored trajectories/s and reward evaluations/s (issue 2, speed).

The search scores ~50 responses per hard sample, so the benchmark does exactly that: for each of
`--scenes` generated scenes it builds `--per-scene` perturbed copies of the expert (speed scaled,
laterally offset, noisy), and times
  - `pdm_score(poses, scene)`            -> "pdms_per_s" (the per-scene precompute is timed too),
  - `total_reward(text, sample, "navsim")`   -> parse + L2 + PDMS per response text,
  - `total_reward(text, sample, "nuscenes")` -> parse + L2/FDE.
Each phase runs `--repeats` times with a cold cache and the median rate is reported (the machine is
shared, single runs vary up to 2x). BLAS/OpenMP threads are pinned to 1 before numpy is imported.
Prints a table and writes JSON (default bench/results/scoring.json, shape in bench/common.py).
Usage: python bench/bench_scoring.py [--scenes 100] [--per-scene 50]
"""
from __future__ import annotations

import os

if __name__ == "__main__":  # one core, pinned before numpy loads; importing the module (tests) leaves the env alone
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import Run, format_table, machine_line  # noqa: E402
from driving.metrics import pdm_score  # noqa: E402
from driving.metrics.scene_data import clear_cache  # noqa: E402
from driving.response import format_response  # noqa: E402
from driving.rewards import total_reward  # noqa: E402
from driving.scenes import generate_samples  # noqa: E402

STEPS = ["Plan: assess the road ahead and keep a safe speed.", "Motion: follow the lane."]


def perturbed(expert: np.ndarray, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n trajectories around the expert: speed x U(0.6, 1.3), lateral offset ramp N(0, 1) m, noise."""
    out = [expert.copy()]
    t = np.arange(1, 9) / 8.0
    for _ in range(n - 1):
        p = expert.copy()
        p[:, :2] *= rng.uniform(0.6, 1.3)
        p[:, 1] += rng.normal(0.0, 1.0) * t
        p[:, :2] += rng.normal(0.0, 0.15, (8, 2))
        p[:, 2] += rng.normal(0.0, 0.02, 8)
        out.append(p)
    return out


def _timed(fn, repeats: int) -> list[float]:
    """Wall seconds of `repeats` runs of fn(), each with a cold scene cache."""
    times = []
    for _ in range(repeats):
        clear_cache()
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def run(scenes: int, per_scene: int, seed: int, repeats: int) -> dict:
    samples = generate_samples(scenes, seed, split="test")
    rng = np.random.default_rng(seed)
    trajectories = [perturbed(np.asarray(s.expert, dtype=float), per_scene, rng) for s in samples]
    texts = [[format_response(STEPS, "Keep lane.", p) for p in group] for group in trajectories]
    count = scenes * per_scene
    pairs = [(s, group) for s, group in zip(samples, trajectories)]
    text_pairs = [(s, group) for s, group in zip(samples, texts)]
    phases = {
        "pdms_per_s": lambda: [pdm_score(p, s.scene) for s, g in pairs for p in g],
        "navsim_reward_per_s": lambda: [total_reward(t, s, "navsim") for s, g in text_pairs for t in g],
        "nuscenes_reward_per_s": lambda: [total_reward(t, s, "nuscenes") for s, g in text_pairs for t in g],
    }
    result: dict = {"scenes": scenes, "responses_per_scene": per_scene, "trajectories": count, "repeats": repeats}
    for name, fn in phases.items():
        rates = sorted(count / t for t in _timed(fn, repeats))
        result[name] = statistics.median(rates)
        result[name.replace("_per_s", "_runs_per_s")] = rates
    result["mean_pdms_of_perturbed"] = float(np.mean([pdm_score(p, s.scene).score for s, g in pairs for p in g]))
    result["threads"] = 1
    return result


PHASES = (("pdms_per_s", "PDMS-scored trajectories/s (pdm_score)"),
          ("navsim_reward_per_s", "navsim rewards/s (parse + L2 + PDMS)"),
          ("nuscenes_reward_per_s", "nuScenes rewards/s (parse + L2/FDE)"))


def report(payload: dict) -> str:
    r = payload["results"]
    table = format_table(["phase (1 core)", "median /s", "runs /s"],
                         [[label, r[key], ", ".join(f"{v:.0f}" for v in r[key.replace("_per_s", "_runs_per_s")])]
                          for key, label in PHASES])
    return table + "\n" + machine_line(payload["machine"])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100, help="generated scenes to score")
    parser.add_argument("--per-scene", type=int, default=50, help="responses scored per scene")
    parser.add_argument("--seed", type=int, default=0, help="generator and perturbation seed")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per phase; the median is reported")
    parser.add_argument("--out", help="JSON path (default bench/results/scoring.json)")
    args = parser.parse_args(argv)
    bench = Run("scoring", vars(args))
    result = run(args.scenes, args.per_scene, args.seed, args.repeats)
    path = bench.finish(result, [], args.out)
    print(report(bench.payload(result)))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
