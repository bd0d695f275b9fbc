"""qsgrpo.local.engine_config: a job's engine section as the settings of the engine it builds."""
from __future__ import annotations

import torch

from qsgrpo.config import JobConfig
from qsgrpo.local import engine_config

JOB = {"seed": 7, "engine": {"dtype": "bfloat16", "max_model_len": 768, "gpu_memory_utilization": 0.85,
                             "tensor_parallel_size": 2, "kv_cache_gib": 0.375, "enforce_eager": False}}


def test_each_engine_field_reaches_the_engine_and_the_cpu_kv_cache_is_kv_cache_gib(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    config = engine_config(JobConfig.model_validate(JOB))
    assert (config.dtype, config.max_model_len, config.tensor_parallel_size, config.enforce_eager, config.seed) == (
        "bfloat16", 768, 2, False, 7)
    assert config.kv_cache_memory_bytes == 3 * 2**27  # 0.375 GiB


def test_on_a_gpu_the_kv_cache_is_sized_by_gpu_memory_utilization(monkeypatch):
    # vLLM ignores gpu_memory_utilization whenever kv_cache_memory_bytes is set (vllm/config/cache.py),
    # so a GPU job's utilisation only acts if no byte size is passed.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    kwargs = engine_config(JobConfig.model_validate(JOB)).llm_kwargs("/m", multimodal=False)
    assert kwargs["kv_cache_memory_bytes"] is None and kwargs["gpu_memory_utilization"] == 0.85
