"""Generator speed: scenes per second for 10,000 synthetic samples (issue 2: under a minute here).

    python bench/bench_generate.py [--n 10000] [--workers 2] [--seed 0]

Times `driving.scenes.generate_samples` end to end (situations, planner rollouts, expert checks
with the PDM scorer, reference progress), prints the rate and writes JSON (default
bench/results/generate.json, shape in bench/common.py); not a test.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy loads; importing the module leaves the env alone

from bench.common import Run, machine_line  # noqa: E402
from driving.scenes import generate_samples  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="JSON path (default bench/results/generate.json)")
    args = parser.parse_args()
    bench = Run("generate", vars(args))
    t0, cpu0 = time.perf_counter(), _cpu()
    samples = generate_samples(args.n, args.seed, workers=args.workers)
    elapsed, cpu = time.perf_counter() - t0, _cpu() - cpu0
    retried = sum(s.meta["generator"]["attempt"] > 0 for s in samples)
    results = {"scenes": len(samples), "workers": args.workers, "seconds": elapsed,
               "scenes_per_s": len(samples) / elapsed, "cpu_ms_per_scene": 1000 * cpu / len(samples),
               "redrawn": retried}
    path = bench.finish(results, [], args.out)
    print(f"{len(samples)} scenes in {elapsed:.1f} s with {args.workers} worker(s): "
          f"{results['scenes_per_s']:.0f} scenes/s, {results['cpu_ms_per_scene']:.1f} ms CPU per scene "
          f"({retried} needed a redraw)")
    print(machine_line(bench.payload(results)["machine"]))
    print(f"wrote {path}")


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the worker processes)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


if __name__ == "__main__":
    main()
