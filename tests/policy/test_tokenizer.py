"""The toy tokenizer: exact round trip, single-token tags, compact numbers, transformers == vLLM."""
from __future__ import annotations

import json
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driving.response import FORMAT_TAGS, format_poses, format_response
from policy.prompting import decode, encode_prompt, encode_response, encode_text
from policy.tokenizer import (BOS, EOS, PAD, RESPONSE_START, load_tokenizer, save_tokenizer, special_ids,
                              train_tokenizer)

POSES = [(3.84, 0.01, 0.01), (7.73, -0.04, 0.01), (11.66, 0.06, -0.01), (15.6, 0.09, 0.01),
         (19.56, -1.11, 0.0), (23.54, -12.12, 0.25), (27.51, 0.13, -0.5), (31.49, 10.14, 1.57)]


def _corpus():
    """Response- and prompt-shaped lines with every two-decimal number in [-40, 40]."""
    lines = []
    for i in range(600):
        a, b = (i % 81) - 40, (i * 7) % 100
        poses = [((a + k) % 41 + b / 100, -a / 3 + k / 7, ((b + k) % 200 - 100) / 100) for k in range(8)]
        lines.append(format_response([f"Ego {a}.{b % 10} m/s, keep lane; next: motion."], "Keep lane.", poses))
        lines.append(f"Command: Go Straight. Speed ({abs(a)}.{b % 10},0.0) m/s, agent car ({a}.{b % 10},3.5).")
    return lines


@pytest.fixture(scope="module")
def tokenizer(tmp_path_factory):
    out = tmp_path_factory.mktemp("tok")
    save_tokenizer(train_tokenizer(_corpus(), vocab_size=1024), out)
    return load_tokenizer(out)


def test_saved_files_and_special_tokens(tokenizer, tmp_path):
    save_tokenizer(tokenizer, tmp_path)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"tokenizer.json", "tokenizer_config.json", "special_tokens_map.json"} <= names
    config = json.loads((tmp_path / "tokenizer_config.json").read_text())
    assert config["tokenizer_class"] in ("TokenizersBackend", "PreTrainedTokenizerFast")  # never a model class
    ids = special_ids(tokenizer)
    assert (ids["pad"], ids["bos"], ids["eos"], ids["response"]) == (0, 1, 2, 3)
    assert (tokenizer.bos_token, tokenizer.eos_token, tokenizer.pad_token) == (BOS, EOS, PAD)
    assert json.loads((tmp_path / "special_tokens_map.json").read_text()) == {  # what older loaders read
        "bos_token": BOS, "eos_token": EOS, "pad_token": PAD, "additional_special_tokens": [RESPONSE_START]}


def test_a_tokenizer_missing_any_one_special_token_is_refused():
    from types import SimpleNamespace  # a tokenizer's lookup alone: the rest is not read

    for missing in (BOS, EOS, PAD, RESPONSE_START):
        lookup = SimpleNamespace(unk_token_id=99, convert_tokens_to_ids=lambda t, m=missing: 99 if t == m else 5)
        with pytest.raises(ValueError, match="lacks the toy policy's special tokens"):
            special_ids(lookup)


def test_tags_are_single_tokens_that_decode_as_text(tokenizer):
    text = format_response(["Scene clear.", "Keep lane."], "Keep lane.", POSES)
    ids = encode_text(tokenizer, text)
    tokens = tokenizer.convert_ids_to_tokens(ids)
    for tag in FORMAT_TAGS:
        assert tokenizer.convert_tokens_to_ids(tag) not in (None, tokenizer.unk_token_id)
        assert len(encode_text(tokenizer, tag)) == 1
        assert tokens.count(tag) == text.count(tag)
    # Kept by the engine's default detokenisation (skip_special_tokens=True); special tokens dropped.
    assert tokenizer.decode(ids, skip_special_tokens=True) == text
    assert decode(tokenizer, [*ids, special_ids(tokenizer)["eos"]]) == text
    assert decode(tokenizer, [special_ids(tokenizer)["bos"], *ids]) == BOS + text
    # A tag glued to other characters is still one token.
    assert encode_text(tokenizer, "x<answer>y")[1] == tokenizer.convert_tokens_to_ids("<answer>")


def test_two_decimal_numbers_cost_two_tokens(tokenizer):
    answer = format_poses(POSES)
    numbers = re.findall(r"-?\d+\.\d\d", answer)
    assert len(numbers) == 24
    pieces = tokenizer.convert_ids_to_tokens(encode_text(tokenizer, answer))
    # Every number is exactly its signed integer part (with the space before it) + its fraction.
    numeric = [p.replace("Ġ", "") for p in pieces if re.fullmatch(r"Ġ?-?\d+|\.\d+", p)]
    assert "".join(numeric) == "".join(numbers)
    assert len(numeric) == 2 * len(numbers)
    # Punctuation costs at most one token between consecutive numbers.
    assert len(pieces) <= 3 * len(numbers) + 8


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=80))
def test_any_text_round_trips(tokenizer, text):
    assert tokenizer.decode(encode_text(tokenizer, text), skip_special_tokens=False) == text


def test_prompt_and_response_convention(tokenizer, toy_samples):
    from driving.prompts import render_prompt
    from driving.teacher import teacher_response

    ids = special_ids(tokenizer)
    sample = toy_samples[0]
    prompt = encode_prompt(tokenizer, sample)
    assert prompt[0] == ids["bos"] and prompt[-1] == ids["response"]
    assert tokenizer.decode(prompt[1:-1]) == render_prompt(sample)
    # With add_special_tokens the post-processor prepends BOS (vLLM's text-prompt path).
    assert tokenizer(render_prompt(sample))["input_ids"] == prompt[:-1]
    response = encode_response(tokenizer, teacher_response(sample))
    assert response[-1] == ids["eos"] and ids["eos"] not in response[:-1]
    assert decode(tokenizer, response) == teacher_response(sample)


def test_transformers_and_vllm_tokenise_identically(toy_cache, toy_engine, toy_samples):
    """vLLM's own tokenizer (the one it uses for text prompts and detokenisation) on the saved files."""
    from driving.prompts import render_prompt
    from driving.teacher import teacher_response

    model_dir = toy_cache / "tiny" / "model"
    hf = load_tokenizer(model_dir)
    vt = toy_engine.tokenizer
    texts = [f(s) for s in toy_samples[:8] for f in (render_prompt, teacher_response)]
    texts += [" ".join(FORMAT_TAGS), f"{BOS}x{EOS}{RESPONSE_START}", "déjà vu 12.34 -0.05 ünïcode ✓ \n\t end"]
    for text in texts:
        assert vt.encode(text) == hf.encode(text)
        assert vt.encode(text, add_special_tokens=False) == hf.encode(text, add_special_tokens=False)
        ids = hf.encode(text, add_special_tokens=False)
        assert vt.decode(ids, skip_special_tokens=True) == hf.decode(ids, skip_special_tokens=True)
    assert (vt.bos_token_id, vt.eos_token_id, vt.pad_token_id) == (hf.bos_token_id, hf.eos_token_id, hf.pad_token_id)


def test_engine_text_is_the_decoded_tokens(toy_cache, toy_engine, toy_samples):
    """vLLM's incremental detokeniser gives the text transformers decodes from the same ids."""
    from actor.engine import SampleRequest

    hf = load_tokenizer(toy_cache / "tiny" / "model")
    requests = [SampleRequest(prefix_ids=tuple(encode_prompt(hf, s)), n=2, max_tokens=96, seed=3)
                for s in toy_samples[:4]]
    for completions in toy_engine.sample(requests):
        for c in completions:
            ids = c.token_ids[:-1] if c.finish_reason == "stop" else c.token_ids
            assert c.text == hf.decode(ids, skip_special_tokens=False)
            assert c.text == decode(hf, c.token_ids)
