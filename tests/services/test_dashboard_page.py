"""The job page rendered from a record and a series (pure; the live page is in test_api_jobs.py)."""
from __future__ import annotations

import re

from services.dashboard import render_dashboard
from services.registry import JobRecord


def _record(**fields) -> JobRecord:
    base = dict(id="0123456789ab", name="toy", state="succeeded", config={}, iterations=5, step=5,
                created_at=0.0, updated_at=0.0)
    return JobRecord(**{**base, **fields})


def _polylines(page: str, series: str) -> list[list[tuple[float, float]]]:
    found = re.findall(rf'<polyline data-series="{series}"[^>]*points="([^"]+)"', page)
    return [[tuple(map(float, p.split(","))) for p in pts.split()] for pts in found]


# The plot box is x in [64, 624], y in [28, 188] (640x220 canvas, margins 64/16/28/32).
def test_curves_are_scaled_to_the_plot_box():
    rewards = [0.2, 0.6, 0.4, 1.0, 0.8]
    series = [{"step": s + 1, "reward_mean": r, "kl_mean": 0.0} for s, r in enumerate(rewards)]
    page = render_dashboard(_record(), series)
    (line,) = _polylines(page, "reward_mean")
    assert [x for x, _ in line] == [64.0, 204.0, 344.0, 484.0, 624.0]  # steps 1..5 evenly over 560 px
    # y = 188 - 160 * (v - 0.2) / 0.8: the max on top, the min at the bottom.
    assert [y for _, y in line] == [188.0, 108.0, 148.0, 28.0, 68.0]
    (flat,) = _polylines(page, "kl_mean")
    assert {y for _, y in flat} == {108.0}  # a constant series sits mid-box
    assert "no data yet" in page  # the buffer chart: no buffer metrics in this series


def test_a_missing_value_breaks_the_line_and_text_is_escaped():
    series = [{"step": 1, "kl_mean": 0.1}, {"step": 2, "kl_mean": None}, {"step": 3, "kl_mean": 0.3}, {"step": 4, "kl_mean": 0.2}]
    page = render_dashboard(_record(state="failed", error="<script>alert(1)</script>"), series)
    assert [len(run) for run in _polylines(page, "kl_mean")] == [1, 2]
    # a value with none beside it: a polyline of one point draws nothing, so it is a dot too (found by
    # review: after step 1 every chart was empty, and an isolated value never showed)
    assert re.findall(r'<circle data-series="kl_mean" cx="([^"]+)" cy="([^"]+)"', page) == [("64.00", "188.00")]
    first = render_dashboard(_record(), series[:1])
    assert re.findall(r'<circle data-series="kl_mean" cx="([^"]+)" cy="([^"]+)"', first) == [("344.00", "108.00")]
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert 'http-equiv="refresh"' not in page  # finished: no self-refresh


def test_a_non_finite_value_breaks_the_line_like_a_missing_one():
    for bad in (float("inf"), float("nan"), float("-inf")):
        series = [{"step": 1, "kl_mean": 0.1}, {"step": 2, "kl_mean": bad}, {"step": 3, "kl_mean": 0.3}]
        page = render_dashboard(_record(), series)
        assert [len(run) for run in _polylines(page, "kl_mean")] == [1, 1] and "nan" not in page.split("<table")[0]
        dots = re.findall(r'<circle data-series="kl_mean" cx="([^"]+)"', page)
        assert dots == ["64.00", "624.00"], bad  # steps 1 and 3, each alone: dots, no line through step 2


def test_the_table_shows_the_latest_step():
    series = [{"step": s, "reward_mean": r} for s, r in ((1, 0.2), (2, 0.5), (3, 0.8))]
    page = render_dashboard(_record(step=3, iterations=3), series)
    assert "<td>step</td><td>3</td>" in page and "<td>reward_mean</td><td>0.8</td>" in page
    assert "<td>reward_mean</td><td>0.2</td>" not in page


def test_active_jobs_refresh_and_empty_series_render():
    page = render_dashboard(_record(state="running", step=0), [])
    assert 'http-equiv="refresh" content="5"' in page
    assert 'http-equiv="refresh" content="5"' in render_dashboard(_record(state="queued", step=0), [])
    assert page.count("<svg") == 4 and page.count("no data yet") == 4


def test_the_response_chart_shows_cut_responses_beside_valid_ones():
    series = [{"step": 1, "format_valid": 0.0, "clip_ratio": 1.0}, {"step": 2, "format_valid": 0.5, "clip_ratio": 0.25}]
    page = render_dashboard(_record(step=2, iterations=2), series)
    (valid,) = _polylines(page, "format_valid")
    (clipped,) = _polylines(page, "clip_ratio")
    # One chart, one scale over both series (0 .. 1): y = 188 - 160 * v.
    assert [y for _, y in valid] == [188.0, 108.0] and [y for _, y in clipped] == [28.0, 148.0]
    assert 'data-title="Responses: format-valid, cut by max_tokens"' in page
