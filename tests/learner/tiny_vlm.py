"""A tiny random Qwen2-VL (and Qwen2.5-VL / Qwen3-VL, `tiny_qwen_vl_family`) and frames for it: the
VLM branch of the learner, on CPU, without a download.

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


def tiny_qwen_vl_family(family: str, seed: int = 0):
    """(model, processor) for a tiny random Qwen2.5-VL (windowed vision attention) or Qwen3-VL
    (deepstack, interleaved multimodal RoPE, 16 px patches): the other Qwen-VL position rules."""
    import torch
    import transformers
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    rope = {"rope_type": "default", "mrope_section": [4, 6, 6], "rope_theta": 1e4}
    text = dict(vocab_size=97, hidden_size=64, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                num_key_value_heads=2, head_dim=32, initializer_range=0.3, pad_token_id=PAD, rope_parameters=rope)
    tokens = dict(image_token_id=IMAGE, video_token_id=96, vision_start_token_id=START, vision_end_token_id=END)
    vision = dict(depth=2, hidden_size=32, intermediate_size=32, num_heads=2, out_hidden_size=64)
    if family == "qwen2_5_vl":
        config = transformers.Qwen2_5_VLConfig(text_config=text, **tokens, vision_config=dict(
            vision, window_size=56, fullatt_block_indexes=[1]))
        cls, patch = transformers.Qwen2_5_VLForConditionalGeneration, 14
    else:
        text["rope_parameters"] = {**rope, "mrope_interleaved": True}
        config = transformers.Qwen3VLConfig(text_config=text, **tokens, vision_config=dict(
            vision, patch_size=16, deepstack_visual_indexes=[0, 1], num_position_embeddings=64))
        cls, patch = transformers.Qwen3VLForConditionalGeneration, 16
    torch.manual_seed(seed)
    return cls(config).eval(), SimpleNamespace(image_processor=Qwen2VLImageProcessorPil(patch_size=patch),
                                               image_token_id=IMAGE)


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
