"""A tiny random Qwen2-VL and frames for it: the VLM branch of the learner, on CPU, without a download.

The model's full processor needs torchvision (absent on CPU), so `processor()` holds only its image
processor and image token id, the two parts `learner.model.collate_vlm` uses."""
from __future__ import annotations

from types import SimpleNamespace

PAD, START, END, IMAGE = 0, 93, 94, 95


def tiny_qwen2_vl(seed: int = 0):
    import torch
    from transformers import Qwen2VLConfig, Qwen2VLForConditionalGeneration

    config = Qwen2VLConfig(
        text_config=dict(vocab_size=97, hidden_size=64, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=2, initializer_range=0.3, pad_token_id=PAD,
                         rope_parameters={"rope_type": "default", "mrope_section": [4, 6, 6], "rope_theta": 1e4}),
        vision_config=dict(depth=1, embed_dim=32, hidden_size=64, num_heads=2, mlp_ratio=2),
        image_token_id=IMAGE, video_token_id=96, vision_start_token_id=START, vision_end_token_id=END)
    torch.manual_seed(seed)
    return Qwen2VLForConditionalGeneration(config).eval()


def processor():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    return SimpleNamespace(image_processor=Qwen2VLImageProcessorPil(), image_token_id=IMAGE)


def write_frames(directory, count: int = 2, seed: int = 0) -> list:
    """`count` random 56 x 84 RGB PNGs: 4 x 6 patches of 14, so 24 / merge 2**2 = 6 tokens each."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(seed)
    paths = []
    for i in range(count):
        paths.append(directory / f"frame{i}.png")
        Image.fromarray(rng.integers(0, 255, (56, 84, 3), dtype=np.uint8)).save(paths[-1])
    return paths
