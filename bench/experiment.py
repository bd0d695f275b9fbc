"""The issue-6 experiment in one command: SFT -> hard subset -> grpo vs qs_grpo -> greedy evaluation.

    python bench/experiment.py --seeds 0,1,2 [--iterations 8] [--low-threshold 1.7] [--jobs 2]

1. The toy SFT policy (`--preset`, built or reused in JobConfig's policy.cache_dir) and the hard
   subset of its synthetic train split (SPEC 7; qsgrpo.run.hard_samples, cached beside the policy).
2. Search probe at the SFT policy (issue 6 items 2 and 3), on the first `--probe-samples` hard
   samples: for each search variant, the MCTS of SPEC 3 with early stopping off (so every variant
   spends its whole budget) against direct root sampling from the same policy: the first G direct
   samples, and as many direct samples as fit in the tokens the search generated for that sample
   ("equal tokens"). Per method: tokens and responses per sample, mean best reward, and the
   fraction of samples with a response >= delta for delta = SPEC delta_hq and `--low-threshold`.
3. For every seed: `qsgrpo train` (its own process) with mode grpo, with qs_grpo at the SPEC
   delta_hq, with qs_grpo at `--low-threshold` (buffer.hq_threshold) and with every `--variant`
   (qs_grpo with more JobConfig overrides, e.g. a search budget), all at the same number of
   iterations and hard samples per iteration, all pinned to the policy and hard subset of step 1
   (policy.model_path, data.hard_split: no job rebuilds the policy). `--jobs` run at once.
4. Greedy evaluation (policy.evaluate, as qsgrpo.run.evaluate_sets does it) of the SFT policy and of
   every run's checkpoints (`--eval-every`) on the first `--eval-samples` held-out samples (the
   test split, continued by the same generator past the built split's end) and their hard subset
   (hard by the SFT policy's greedy results), with one engine.
5. The tables (mean ± sample std over seeds) and the reward curves (docs/results/reward_curves.png)
   are written by bench/report.py into the generated block of `--doc` (docs/RESULTS.md); text
   outside the block stays.
Everything the document cites comes from this command's own outputs (JSON under --work-dir).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_e2e import read_metrics, train_command  # noqa: E402
from bench.common import (machine_info, mean_spread, pinned_overrides, pinned_policy, set_threads,  # noqa: E402
                          toy_policy, write_json)
from bench.report import BENCH_BEGIN, BENCH_END, METRICS, publish, render_benches, write_doc  # noqa: E402
from bench.search_probe import search_probe  # noqa: E402
from driving.datasets import load_jsonl  # noqa: E402


# --------------------------------------------------------------------------------- training runs
def parse_variant(text: str) -> dict:
    """`--variant "TAG:key=value,key=value"` -> a qs_grpo run spec's tag and JobConfig overrides."""
    from qsgrpo.cli import parse_overrides

    tag, sep, pairs = text.partition(":")
    if not sep or not tag.strip():
        raise ValueError(f"--variant {text!r}: expected 'TAG:key=value[,key=value...]'")
    pairs = [p.strip() for p in pairs.split(",") if p.strip()]
    for pair in pairs:
        key, eq, _ = pair.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"--variant {text!r}: {pair!r} is not key=value")
    return {"tag": tag.strip(), "overrides": parse_overrides(pairs)}


def run_specs(seeds: list[int], spec_threshold: float, low: float | None, variants: Sequence[dict] = ()) -> list[dict]:
    """Per seed: grpo, qs_grpo at the SPEC delta_hq, qs_grpo at `low` (if any), then every variant;
    grpo first, since the verdicts compare every later tag with it."""
    extra = ([{"tag": f"qs_grpo d={low}", "overrides": {"buffer.hq_threshold": low}}] if low is not None else []) + list(variants)
    specs = []
    for seed in seeds:
        specs.append({"tag": "grpo", "mode": "grpo", "seed": seed, "overrides": {}})
        specs.append({"tag": f"qs_grpo d={spec_threshold}", "mode": "qs_grpo", "seed": seed, "overrides": {}})
        specs += [{"tag": v["tag"], "mode": v["overrides"].get("mode", "qs_grpo"), "seed": seed, "overrides": v["overrides"]}
                  for v in extra]
    return specs


def run_slug(spec: dict) -> str:
    """A file-name-safe name of one run: its tag and seed."""
    tag = "".join(c if c.isalnum() or c in ".-" else "-" for c in spec["tag"].replace("=", ""))
    return f"{tag}-s{spec['seed']}"


def run_one(spec: dict, base: dict, work: Path) -> dict:
    """One `qsgrpo train` process; its summary, metrics rows, evaluations and wall seconds."""
    slug = run_slug(spec)
    out = work / slug
    overrides = {**base, **spec["overrides"], "mode": spec["mode"], "seed": spec["seed"], "out_dir": str(out),
                 "name": f"exp-{slug}"}
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    with (work / f"{slug}.log").open("w") as log:
        code = subprocess.run(train_command(overrides), cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    wall = time.perf_counter() - started
    if code != 0:
        raise RuntimeError(f"{slug} failed ({code}):\n{(work / f'{slug}.log').read_text()[-3000:]}")
    rows = read_metrics(out)
    return {**spec, "out_dir": str(out), "wall_s": wall, "metrics": rows,
            "tokens_generated": sum(r["tokens_generated"] for r in rows),
            "seconds_per_iteration": statistics.mean(r["time_iteration"] for r in rows)}


def checkpoints(out_dir: str | Path) -> list[tuple[int, Path]]:
    """(step, policy dir) of every checkpoint of a job, by step."""
    root = Path(out_dir) / "checkpoints"
    found = [(int(p.name.removeprefix("step_")), p / "policy") for p in root.glob("step_*") if (p / "meta.json").exists()]
    return sorted(found)


def held_out_samples(data_dir: Path, n: int, data_seed: int) -> list:
    """The first n samples of the test split in `data_dir`; past the split's end, the generator's next
    test-split samples of the build's `data_seed` (driving.scenes.generate_samples is indexed: sample i
    of (seed, split) is the same however it is made, from a random stream of its own split)."""
    from driving.scenes import generate_samples

    test = load_jsonl(data_dir / "test.jsonl")[:n]
    if len(test) < n:
        test += generate_samples(n - len(test), data_seed, split="test", start=len(test))
    return test


def evaluate_runs(job, pinned: dict, runs: list[dict], eval_samples: int) -> dict:
    """Greedy evaluation (qsgrpo.run.evaluate_sets' functions) of the SFT policy and of every checkpoint
    of every run, with ONE engine whose weights are swapped per checkpoint. The held-out hard set is
    fixed by the SFT policy's results (SPEC 7 rule). Adds run["eval"] = {"before", "after"} and
    run["curve"] = [(step, held-out hard reward, held-out reward)]; returns the SFT evaluation."""
    from learner.model import load_policy, state_dict_for_engine
    from policy.build import PRESETS
    from policy.evaluate import evaluate_samples, is_hard, summarize
    from policy.tokenizer import load_tokenizer
    from qsgrpo.local import make_engine

    held_out = held_out_samples(Path(pinned["data_dir"]), eval_samples, PRESETS[job.policy.preset].data_seed)
    tokenizer = load_tokenizer(pinned["model_dir"])
    engine = make_engine(job, pinned["model_dir"])
    try:
        _, sft_records = evaluate_samples(engine, tokenizer, held_out, job.benchmark)
        d = job.data
        hard_ids = {r["sample_id"] for r in sft_records if is_hard(r, job.benchmark, d.l2_threshold, d.pdms_threshold)}

        def sets(records):
            return {"held_out": summarize(records), "held_out_hard": summarize([r for r in records if r["sample_id"] in hard_ids])}

        sft = sets(sft_records)
        for run in runs:
            run["curve"] = [(0, sft["held_out_hard"]["reward_mean"], sft["held_out"]["reward_mean"])]
            for step, policy_dir in checkpoints(run["out_dir"]):
                engine.load_weights(state_dict_for_engine(load_policy(policy_dir)), engine.version + 1)
                after = sets(evaluate_samples(engine, tokenizer, held_out, job.benchmark)[1])
                run["curve"].append((step, after["held_out_hard"]["reward_mean"], after["held_out"]["reward_mean"]))
            run["eval"] = {"before": sft, "after": after}
    finally:
        engine.close()
    return sft


def aggregate(runs: list[dict]) -> dict:
    """Per run tag (and 'SFT'), per evaluation set and metric: mean ± std over seeds; budgets too."""
    tags = list(dict.fromkeys(r["tag"] for r in runs))
    out: dict = {}
    for split in ("held_out_hard", "held_out"):
        table = {"SFT": {k: mean_spread([r["eval"]["before"][split].get(k) for r in runs if r["tag"] == tags[0]])
                         for k, _, _ in METRICS}}
        for tag in tags:
            table[tag] = {k: mean_spread([r["eval"]["after"][split].get(k) for r in runs if r["tag"] == tag])
                          for k, _, _ in METRICS}
        table["n"] = runs[0]["eval"]["before"][split].get("n")
        out[split] = table
    out["budget"] = {tag: {"tokens_generated": mean_spread([r["tokens_generated"] for r in runs if r["tag"] == tag]),
                           "seconds_per_iteration": mean_spread([r["seconds_per_iteration"] for r in runs if r["tag"] == tag]),
                           "wall_s": mean_spread([r["wall_s"] for r in runs if r["tag"] == tag]),
                           "buffer_size_end": mean_spread([r["metrics"][-1]["buffer_size"] for r in runs if r["tag"] == tag]),
                           "buffer_hits": mean_spread([sum(m["buffer_hits"] for m in r["metrics"]) for r in runs if r["tag"] == tag]),
                           "searches": mean_spread([sum(m["searches"] for m in r["metrics"]) for r in runs if r["tag"] == tag])}
                     for tag in tags}
    return out


def command_line(argv: Sequence[str]) -> str:
    """The command as a shell would take it again (arguments with spaces quoted)."""
    return shlex.join(["python", "bench/experiment.py", *argv])


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--cache-dir", help="toy policy cache (default: JobConfig's policy.cache_dir)")
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--samples-per-iteration", type=int, default=8)
    parser.add_argument("--max-hard", type=int, default=32, help="hard samples used for training (revisits feed the buffer)")
    parser.add_argument("--eval-samples", type=int, default=100,
                        help="held-out (test split) samples evaluated; past the built split, the generator's next ones")
    parser.add_argument("--eval-every", type=int, default=0, help="checkpoint (and evaluate) every N iterations; 0: at the end")
    parser.add_argument("--low-threshold", type=float, default=1.7, help="the lower delta_hq also run (<= 0: none)")
    parser.add_argument("--variant", action="append", default=[], metavar="TAG:KEY=VALUE[,KEY=VALUE]",
                        help="one more qs_grpo run per seed with these JobConfig overrides, e.g. "
                             "'qs_grpo K=12 B=4:search.k=12,search.b=4'")
    parser.add_argument("--probe-samples", type=int, default=16)
    parser.add_argument("--jobs", type=int, default=2, help="training processes at once")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more JobConfig overrides")
    parser.add_argument("--work-dir", default=str(ROOT / "runs" / "experiment"))
    parser.add_argument("--doc", default=str(ROOT / "docs" / "RESULTS.md"))
    parser.add_argument("--skip-probe", action="store_true", help="reuse the probe JSON of a previous run")
    parser.add_argument("--render-only", action="store_true",
                        help="only rewrite the experiment block and the plot from --work-dir/experiment.json, run nothing")
    parser.add_argument("--benches-only", action="store_true",
                        help="only rewrite the benches block of --doc from bench/results/*.json, run nothing")
    return parser.parse_args(argv)


def base_overrides(args) -> dict:
    from qsgrpo.cli import parse_overrides_or_exit

    base = {"policy.preset": args.preset, "iterations": args.iterations, "evaluate": False,
            "data.samples_per_iteration": args.samples_per_iteration, "data.max_hard_samples": args.max_hard,
            "checkpoint_every": args.eval_every or args.iterations}
    if args.cache_dir:
        base["policy.cache_dir"] = args.cache_dir
    base.update(parse_overrides_or_exit(args.set, "bench/experiment.py"))
    return base


def prepare(job, args, thresholds, work: Path) -> dict:
    """The pinned policy and hard subset (bench.common.pinned_policy) and the search probe, one engine."""
    from policy.tokenizer import load_tokenizer
    from qsgrpo.local import make_engine
    from qsgrpo.run import prepare_policy

    model_dir, _, _ = prepare_policy(job)
    engine = make_engine(job, str(model_dir))
    try:
        pinned = pinned_policy(job, work / "hard.jsonl", engine)
        hard = load_jsonl(pinned["hard_split"])[: args.max_hard]
        probe_path = work / "probe.json"
        if args.skip_probe and probe_path.exists():
            probe = json.loads(probe_path.read_text())
        else:
            probe = search_probe(engine, load_tokenizer(model_dir), hard[: args.probe_samples], job, thresholds)
            write_json(probe_path, probe)
    finally:
        engine.close()
    return {"pinned": pinned, "hard_used": len(hard), "hard_selected": pinned["hard_selected"], "probe": probe}


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.benches_only:
        write_doc(Path(args.doc), render_benches(ROOT / "bench" / "results"), BENCH_BEGIN, BENCH_END)
        print(f"rewrote the benches block of {args.doc}")
        return
    if args.render_only:
        publish(json.loads((Path(args.work_dir) / "experiment.json").read_text()), Path(args.doc))
        return
    set_threads(1)
    from qsgrpo.config import load_config

    started, machine = time.time(), machine_info()
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = [parse_variant(v) for v in args.variant]  # a malformed one fails before any work
    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    built = toy_policy(args.preset, args.cache_dir)
    base = base_overrides(args)
    scratch = {"out_dir": str(work / "prepare"), "name": "exp-prepare"}
    job = load_config(overrides={**base, **scratch})
    for v in variants:  # an unknown or invalid override fails here, not after the probe
        load_config(overrides={**base, **v["overrides"], **scratch})
    low = args.low_threshold if args.low_threshold > 0 else None
    own = [v["overrides"]["buffer.hq_threshold"] for v in variants if "buffer.hq_threshold" in v["overrides"]]
    thresholds = list(dict.fromkeys([job.hq_threshold] + ([low] if low is not None else []) + own))
    prepared = prepare(job, args, thresholds, work)
    print(f"probe done after {time.time() - started:.0f} s", flush=True)
    specs = run_specs(seeds, job.hq_threshold, low, variants)
    pinned = {**base, **pinned_overrides(prepared["pinned"])}
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        runs = list(pool.map(lambda spec: run_one(spec, pinned, work), specs))
    print(f"training done after {time.time() - started:.0f} s", flush=True)
    evaluate_runs(job, prepared["pinned"], runs, args.eval_samples)
    report = {"command": command_line(argv if argv is not None else sys.argv[1:]),
              "config": {**vars(args), "seeds": seeds, "job": job.model_dump()},
              "policy": {"parameters": built.manifest["parameters"], "sft_final_loss": built.manifest["sft"]["final_loss"]},
              **prepared, "runs": [{k: v for k, v in r.items()} for r in runs], "aggregate": aggregate(runs)}
    end = machine_info()
    report["machine"] = {**end, "load_avg_start": machine["load_avg"], "load_avg_end": end["load_avg"]}
    report["wall_s"] = time.time() - started
    report["finished_at"] = time.strftime("%Y-%m-%d %H:%M %Z")
    write_json(work / "experiment.json", report)
    publish(report, Path(args.doc))
    print(f"wrote {work / 'experiment.json'} in {report['wall_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
