"""The job page (`GET /jobs/{id}/dashboard`): reward, KL, response-validity and buffer curves as inline SVG.

A pure function of a job record and its metric series: one self-contained HTML page, no script,
no CDN, so it works offline and behind any proxy. Each chart scales its own series to the plot
box (x = iteration step, y = value, larger values higher); a missing or non-finite value breaks
the line, and a value with none beside it is a dot. Pages of jobs still active refresh themselves every 5 s.
"""
from __future__ import annotations

import html
import math
from typing import Any, Sequence

from services.registry import ACTIVE_STATES, JobRecord

CHARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Reward", ("reward_mean", "reward_max")),
    ("KL to the reference policy", ("kl_mean",)),
    ("Responses: format-valid, cut by max_tokens", ("format_valid", "clip_ratio")),
    ("High-quality buffer", ("buffer_size", "buffer_hits")),
)
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")
WIDTH, HEIGHT, LEFT, RIGHT, TOP, BOTTOM = 640, 220, 64, 16, 28, 32


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


def _fmt(value: float) -> str:
    return f"{value:.4g}"


def _scale(value: float, lo: float, hi: float, start: float, length: float) -> float:
    return start + (0.5 if hi == lo else (value - lo) / (hi - lo)) * length


def _segments(points: Sequence[tuple[float, float | None]]) -> list[list[tuple[float, float]]]:
    """Runs of consecutive points with a value (a None breaks the line)."""
    runs: list[list[tuple[float, float]]] = [[]]
    for x, y in points:
        if y is None:
            runs.append([])
        else:
            runs[-1].append((x, y))
    return [run for run in runs if run]


def chart_svg(title: str, series: Sequence[dict[str, Any]], keys: Sequence[str]) -> str:
    """One SVG line chart of `keys` over the series' steps."""
    steps = [float(entry["step"]) for entry in series]
    values = {k: [_number(entry.get(k)) for entry in series] for k in keys}
    present = [v for vs in values.values() for v in vs if v is not None]
    plot_w, plot_h = WIDTH - LEFT - RIGHT, HEIGHT - TOP - BOTTOM
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" class="chart" data-title="{html.escape(title)}" '
             f'width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}">',
             f'<text x="{LEFT}" y="18" font-weight="bold">{html.escape(title)}</text>',
             f'<rect x="{LEFT}" y="{TOP}" width="{plot_w}" height="{plot_h}" fill="none" stroke="#999"/>']
    if not present:
        parts.append(f'<text x="{LEFT + 8}" y="{TOP + 24}">no data yet</text></svg>')
        return "".join(parts)
    lo, hi = min(present), max(present)
    s0, s1 = min(steps), max(steps)
    parts += [f'<text x="{LEFT - 6}" y="{TOP + 10}" text-anchor="end">{_fmt(hi)}</text>',
              f'<text x="{LEFT - 6}" y="{TOP + plot_h}" text-anchor="end">{_fmt(lo)}</text>',
              f'<text x="{LEFT}" y="{HEIGHT - 10}">step {int(s0)}</text>',
              f'<text x="{LEFT + plot_w}" y="{HEIGHT - 10}" text-anchor="end">step {int(s1)}</text>']
    for i, key in enumerate(keys):
        colour = COLOURS[i % len(COLOURS)]
        points = [(_scale(s, s0, s1, LEFT, plot_w), None if v is None else _scale(v, lo, hi, TOP + plot_h, -plot_h))
                  for s, v in zip(steps, values[key])]
        for run in _segments(points):
            coords = " ".join(f"{x:.2f},{y:.2f}" for x, y in run)
            parts.append(f'<polyline data-series="{key}" fill="none" stroke="{colour}" stroke-width="2" '
                         f'points="{coords}"/>')
            if len(run) == 1:  # a line of one point draws nothing (butt caps): a dot instead (found by review)
                parts.append(f'<circle data-series="{key}" cx="{run[0][0]:.2f}" cy="{run[0][1]:.2f}" r="3" '
                             f'fill="{colour}"/>')
        parts.append(f'<text x="{LEFT + 8 + 150 * i}" y="{TOP + 16}" fill="{colour}">{key}</text>')
    parts.append("</svg>")
    return "".join(parts)


def render_dashboard(record: JobRecord, series: Sequence[dict[str, Any]]) -> str:
    """The whole page for `record` with its per-iteration `series` (ordered by step)."""
    name, state = html.escape(record.name), html.escape(record.state)
    refresh = '<meta http-equiv="refresh" content="5">' if record.state in ACTIVE_STATES else ""
    latest = series[-1] if series else {}
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
                   for k, v in latest.items())
    error = f"<pre class='error'>{html.escape(record.error)}</pre>" if record.error else ""
    charts = "".join(f"<div>{chart_svg(title, series, keys)}</div>" for title, keys in CHARTS)
    return (
        "<!DOCTYPE html><html><head><meta charset='utf-8'>" + refresh +
        f"<title>{name} · {state}</title>"
        "<style>body{font-family:sans-serif;margin:2em}td{padding:0 1em 0 0}"
        ".error{color:#a00;white-space:pre-wrap}</style></head><body>"
        f"<h1>{name}</h1><p>job <code>{html.escape(record.id)}</code> · state <b>{state}</b> · "
        f"step {record.step} of {record.iterations}</p>{error}{charts}"
        f"<h2>Latest metrics</h2><table>{rows}</table></body></html>"
    )
