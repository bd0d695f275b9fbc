"""`python -m policy build | evaluate | select-hard`: argument parsing and wiring only.

  build        --preset tiny|default --cache DIR [--force] [--quiet] [--threads N]
  evaluate     --model DIR --split FILE --benchmark navsim|nuscenes --out FILE.json [--limit N]
  select-hard  --model DIR --split FILE --benchmark navsim|nuscenes --out hard.jsonl
               [--l2-threshold 0.5] [--pdms-threshold 0.8] [--report FILE.json]
  render       --eval FILE.json [--doc docs/POLICY.md]   (Markdown table; --doc rewrites its marked block)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from policy import evaluate as ev
from policy.build import PRESETS, build
from qsgrpo import jsondata


def _build(args) -> int:
    started = time.perf_counter()
    result = build(args.preset, args.cache, force=args.force, progress=not args.quiet, threads=args.threads or None)
    m = result.manifest
    state = "reused" if result.reused else f"built in {time.perf_counter() - started:.0f} s"
    print(f"{args.preset}: {state} -> {result.model_dir}")
    print(f"  vocab {m['vocab_size']}, parameters {m['parameters']:,}, "
          f"SFT loss {m['sft']['first_loss']:.3f} -> {m['sft']['final_loss']:.3f}")
    for name in ("prompt_tokens", "response_tokens"):
        s = m[name]
        print(f"  {name}: mean {s['mean']:.0f}, p95 {s['p95']:.0f}, max {s['max']:.0f}")
    for split, path in result.splits.items():
        print(f"  {split}: {path}")
    return 0


def _evaluated(args):
    from driving.datasets import load_jsonl

    samples = load_jsonl(args.split)
    if args.limit:
        samples = samples[: args.limit]
    started = time.perf_counter()
    summary, records = ev.evaluate_model(args.model, samples, args.benchmark, max_tokens=args.max_tokens)
    run = {"model": str(args.model), "split": str(args.split), "benchmark": args.benchmark,
           "decoding": {"temperature": 0.0, "top_p": 1.0, "n": 1, "max_tokens": args.max_tokens},
           "wall_s": time.perf_counter() - started}
    return samples, summary, records, run


def _write_json(path, payload) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(jsondata.dumps(payload, indent=2) + "\n")


def _evaluate(args) -> int:
    _, summary, records, run = _evaluated(args)
    _write_json(args.out, {"run": run, "metrics": summary, "per_sample": records})
    print(ev.format_table(summary, title=f"{args.model} on {args.split} ({args.benchmark}, greedy)"))
    return 0


def _select_hard(args) -> int:
    from driving.datasets import write_jsonl

    samples, summary, records, run = _evaluated(args)
    hard = [s for s, r in zip(samples, records)
            if ev.is_hard(r, args.benchmark, args.l2_threshold, args.pdms_threshold)]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_jsonl(args.out, hard)
    run["thresholds"] = {"l2_3s": args.l2_threshold, "pdms": args.pdms_threshold}
    if args.report:
        _write_json(args.report, {"run": run, "metrics": summary, "hard_ids": [s.sample_id for s in hard],
                                  "per_sample": records})
    print(f"{len(hard)} of {len(samples)} samples are hard ({args.benchmark}) -> {args.out}")
    return 0


def _render(args) -> int:
    try:
        payload = json.loads(Path(args.eval).read_text())
    except (OSError, ValueError) as exc:  # found by review: a traceback
        print(f"--eval {args.eval}: cannot read it as JSON ({exc})", file=sys.stderr)
        return 2
    if not (isinstance(payload, dict) and isinstance(payload.get("metrics"), dict)
            and isinstance(payload.get("run"), dict)):
        print(f"--eval {args.eval}: not a JSON file written by `evaluate` (an object with 'run' and 'metrics')",
              file=sys.stderr)
        return 2
    if args.doc:
        Path(args.doc).write_text(ev.render_into(Path(args.doc).read_text(), payload))
    print(ev.format_markdown(payload))
    return 0


def _existing(kind: str):
    """An argparse type: a path that exists and is a file (`kind` "file") or a directory ("dir")."""
    def check(value: str) -> str:
        path = Path(value)  # a file may be a pipe (`--eval /dev/stdin`): anything but a directory
        found = path.is_dir() if kind == "dir" else path.exists() and not path.is_dir()
        if not found:
            raise argparse.ArgumentTypeError(f"{value} is not an existing {'directory' if kind == 'dir' else 'file'}")
        return value
    return check


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m policy", description="Toy policy: build, evaluate, select hard samples.")
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build (or reuse) the toy policy: data -> tokenizer -> model -> SFT")
    b.add_argument("--preset", choices=sorted(PRESETS), default="default")
    b.add_argument("--cache", required=True, help="cache directory; the build lands in CACHE/PRESET")
    b.add_argument("--force", action="store_true", help="rebuild even when a matching build exists")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--threads", type=int, default=1,
                   help="torch threads for training (0: torch's default); 1 is fastest on a busy 2-core machine")
    b.set_defaults(func=_build)
    for name, func, help_ in (("evaluate", _evaluate, "greedy evaluation of a checkpoint over a split (SPEC 7)"),
                              ("select-hard", _select_hard, "write the hard subset of a split (SPEC 7)")):
        e = sub.add_parser(name, help=help_)
        e.add_argument("--model", required=True, type=_existing("dir"), help="Hugging Face checkpoint directory")
        e.add_argument("--split", required=True, type=_existing("file"), help="JSONL split of samples")
        e.add_argument("--benchmark", choices=ev.BENCHMARKS, required=True)
        e.add_argument("--out", required=True, help="metrics JSON (evaluate) or hard-subset JSONL (select-hard)")
        e.add_argument("--limit", type=int, default=0, help="only the first N samples (0: all)")
        e.add_argument("--max-tokens", type=int, default=ev.DEFAULT_MAX_TOKENS, help="generation cap per response")
        e.set_defaults(func=func)
        if name == "select-hard":
            e.add_argument("--l2-threshold", type=float, default=ev.HARD_L2_3S, help="nuScenes-style: L2@3s above this (m)")
            e.add_argument("--pdms-threshold", type=float, default=ev.HARD_PDMS, help="NAVSIM-style: PDMS below this")
            e.add_argument("--report", help="also write the metrics and per-sample records as JSON")
    r = sub.add_parser("render", help="print an evaluate JSON as a Markdown table (optionally into a doc)")
    r.add_argument("--eval", required=True, type=_existing("file"), help="JSON written by `evaluate`")
    r.add_argument("--doc", type=_existing("file"), help="Markdown file whose toy-policy-eval block is replaced by the table")
    r.set_defaults(func=_render)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
