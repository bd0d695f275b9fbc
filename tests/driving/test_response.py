"""The strict response parser (SPEC 0): exact round trip with format_response, clear reasons, no raising."""
from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driving.response import FORMAT_TAGS, format_response, parse_response

POSES = [[0.5 * k + 0.25, -0.1 * k, 0.01 * k] for k in range(1, 9)]
GOOD = format_response(["Plan: keep lane.", "Motion: hold 8 m/s."], "Keep lane at 8 m/s.", POSES)

unit_text = st.text(min_size=1, max_size=40).filter(lambda s: s.strip() and not any(t in s for t in FORMAT_TAGS))
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


def test_good_response_parses():
    r = parse_response(GOOD)
    assert r.ok and r.error is None
    assert r.steps == ["Plan: keep lane.", "Motion: hold 8 m/s."]
    assert r.meta_action == "Keep lane at 8 m/s."
    assert r.poses.shape == (8, 3) and r.poses.dtype == np.float64
    np.testing.assert_allclose(r.poses, np.round(POSES, 2))


@given(st.lists(unit_text, min_size=1, max_size=5), unit_text,
       st.lists(st.tuples(finite, finite, finite), min_size=8, max_size=8))
def test_accepts_exactly_what_format_response_writes(steps, meta, poses):
    r = parse_response(format_response(steps, meta, poses))
    assert r.ok, r.error
    assert r.steps == steps and r.meta_action == meta
    np.testing.assert_allclose(r.poses, [[float(f"{v:.2f}") for v in p] for p in poses], atol=1e-9)


def test_whitespace_between_and_around_tags_is_allowed():
    spaced = "\n " + GOOD.replace("><", ">\n\t <").replace("<answer>", "<answer> \n") + "\n"
    r = parse_response(spaced)
    assert r.ok, r.error
    np.testing.assert_allclose(r.poses, np.round(POSES, 2))
    loose = GOOD.replace(", ", " ,  ").replace("(", "( ").replace(")", " )")
    assert parse_response(loose).ok


@pytest.mark.parametrize(
    "text, reason",
    [
        (GOOD + "x", "outside"),
        ("Sure! " + GOOD, "outside"),
        (GOOD + "</s>", "outside"),
        (GOOD.replace("Plan: keep lane.", "  "), "empty <think_step>"),
        (GOOD.replace("Keep lane at 8 m/s.", ""), "empty <meta_action>"),
        (GOOD.split("<meta_action>")[0], "meta_action"),
        (GOOD[GOOD.index("<meta_action>"):], "think_step"),
        (GOOD.replace("<meta_action>", "<meta_action>x</meta_action><meta_action>"), "exactly one"),
        (GOOD + "<answer>(1, 2, 3)</answer>", "exactly one"),
        (GOOD.replace("<meta_action>", "<think_step>late</think_step><meta_action>", 1).replace(
            "</meta_action>", "</meta_action><think_step>after</think_step>"), "exactly one"),
        (GOOD.replace("Plan: keep lane.", "Plan <answer> inside"), "not closed"),
        (GOOD.replace("Plan: keep lane.", "Plan <think_step>nested</think_step>"), "not closed"),
        (GOOD[:-5], "never closed"),
        (GOOD.replace("</think_step>", "", 1), "not closed"),
        (GOOD.replace("</meta_action>", "</think_step>"), "not closed"),  # closed by another tag's close
        (GOOD.replace("</think_step><think_step>", "</think_step>junk<think_step>"), "outside"),  # between units
        (GOOD.replace("<think_step>", "</think_step>", 1), "unexpected"),
        (GOOD.replace("(4.25, -0.80, 0.08)", ""), "unparseable point 8"),
        (GOOD.replace(", (4.25, -0.80, 0.08)", ""), "got 7"),
        (GOOD.replace("</answer>", ", (1, 2, 3)</answer>"), "more than 8"),
        (GOOD.replace("(0.75, -0.10, 0.01)", "(0.75, -0.10)"), "unparseable point 1"),
        (GOOD.replace("(0.75, -0.10, 0.01)", "[0.75, -0.10, 0.01]"), "unparseable point"),
        (GOOD.replace("(0.75, -0.10, 0.01)", "(nan, 0, 0)"), "unparseable point"),
        (GOOD.replace("(0.75, -0.10, 0.01)", "(inf, 0, 0)"), "unparseable point"),
        (GOOD.replace("(0.75, -0.10, 0.01)", "(1e999, 0, 0)"), "not finite"),
        (GOOD.replace("(0.75, -0.10, 0.01)", "(\u0663, 0, 0)"), "unparseable point"),  # Arabic-Indic digit
        (GOOD.replace(", (1.25", " (1.25"), "got 1"),
        (GOOD.replace("</answer>", " m</answer>"), "unparseable text"),
        ("", "think_step"),
        ("   ", "think_step"),
    ],
)
def test_invalid_responses_say_why(text, reason):
    r = parse_response(text)
    assert not r.ok and r.poses is None and r.steps == []
    assert reason in r.error


def test_not_a_string_is_invalid_not_an_exception():
    for value in (None, b"<think_step>", 3, ["x"]):
        assert not parse_response(value).ok


@settings(max_examples=400)
@given(st.text())
def test_never_raises_on_any_text(text):
    r = parse_response(text)
    assert r.ok in (True, False)
    assert (r.error is None) == r.ok


pieces = st.sampled_from(list(FORMAT_TAGS) + ["(", ")", ",", " ", "\n", "1.5", "-2", "e9", "nan", "inf", "x", "1e999"])


@settings(max_examples=400)
@given(st.lists(pieces, max_size=60), st.integers(0, 400), st.integers(0, 400), st.text(max_size=5))
def test_never_raises_on_mutated_responses(junk, cut, at, insert):
    mutated = (GOOD[:cut], GOOD[:at] + insert + GOOD[at:], GOOD[:at] + "".join(junk) + GOOD[at:], "".join(junk))
    for text in mutated:
        r = parse_response(text)
        assert (r.error is None) == r.ok
        if r.ok:
            assert r.poses.shape == (8, 3) and np.isfinite(r.poses).all()


@pytest.mark.parametrize(
    "huge",
    [
        "a" * 10_000_000,
        "<" * 10_000_000,
        "<answer>" * 1_250_000,
        GOOD.replace("<answer>(", "<answer>(" + "1" * 10_000_000),
        GOOD.replace("<answer>", "<answer>" + "(1," * 3_000_000),
        GOOD.replace("<answer>", "<answer>" + " " * 10_000_000),
        "<think_step>ab</think_step>" * 370_000 + GOOD,
        GOOD.replace("Plan: keep lane.", "p" * 10_000_000),
    ],
    ids=["letters", "angles", "opens", "digits", "parens", "spaces", "many-steps", "long-step"],
)
def test_huge_strings_are_handled_quickly(huge):
    start = time.perf_counter()
    r = parse_response(huge)
    assert time.perf_counter() - start < 3.0
    assert (r.error is None) == r.ok


@settings(max_examples=12, deadline=None)
@given(st.lists(pieces, min_size=1, max_size=8), st.booleans())
def test_never_raises_on_ten_megabyte_repetitions(pattern, wrap):
    unit = "".join(pattern) or "x"
    body = unit * (10_000_000 // len(unit) + 1)
    text = GOOD.replace("<answer>", "<answer>" + body) if wrap else body
    start = time.perf_counter()
    r = parse_response(text)
    assert time.perf_counter() - start < 3.0
    assert (r.error is None) == r.ok
