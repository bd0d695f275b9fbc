"""Run by tests/actor/test_vllm_engine.py in a process of its own: a multiprocess-mode engine (its
engine core is another process, whose generators this process's seeding does not reach) samples
unseeded requests, twice after the same `torch.manual_seed` and once in between. Prints the draws
as one JSON line. Usage: python -m tests.actor.multiprocess_seeding MODEL_DIR"""
from __future__ import annotations

import json
import sys


def main(model_dir: str) -> None:
    import torch

    from actor.engine import SampleRequest
    from actor.vllm_engine import EngineConfig, VLLMEngine

    engine = VLLMEngine(model_dir, EngineConfig(in_process=False, kv_cache_memory_bytes=32 << 20,
                                                max_model_len=256, seed=0))
    try:
        request = SampleRequest(tuple(range(10, 40)), n=3, max_tokens=16)
        draws = {}
        for name, reseed in (("first", True), ("continued", False), ("reseeded", True)):
            if reseed:
                torch.manual_seed(5)
            draws[name] = [c.token_ids for c in engine.sample([request])[0]]
        print(json.dumps({"samples_elsewhere": engine.samples_elsewhere, **draws}), flush=True)
    finally:
        engine.close()


if __name__ == "__main__":  # multiprocess mode spawns: the guard is required
    main(sys.argv[1])
