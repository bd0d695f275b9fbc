"""The files a resume rewrites (metrics.jsonl, config.json) survive a write that fails part-way.

Found by review: both were rewritten in place, so a crash or a full disk during the rewrite left
metrics.jsonl empty (the checkpoint's rows lost for good) or config.json cut (every later resume
refused). The failure here is real: the writing process runs under RLIMIT_FSIZE, so the kernel
refuses every byte past the limit (EFBIG), as a full disk refuses them (ENOSPC)."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from qsgrpo.config import load_config

ROOT = Path(__file__).resolve().parents[2]
LIMITED = """
import resource, signal, sys
sys.path.insert(0, {root!r})
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing us
{setup}
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
try:
    {call}
except OSError as exc:
    print("refused", exc.errno)
"""


def run_limited(setup: str, call: str, limit: int = 16) -> str:
    code = LIMITED.format(root=str(ROOT), setup=textwrap.dedent(setup), limit=limit, call=call)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env={"PYTHONDONTWRITEBYTECODE": "1", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_cutting_metrics_back_keeps_every_row_when_the_write_fails(tmp_path):
    rows = "".join(json.dumps({"step": s, "reward_mean": 0.1 * s}) + "\n" for s in (1, 2, 3))
    (tmp_path / "metrics.jsonl").write_text(rows)
    said = run_limited("from qsgrpo.loop import drop_metrics_after",
                       f"drop_metrics_after({str(tmp_path)!r}, 2)")
    assert said.startswith("refused")
    assert (tmp_path / "metrics.jsonl").read_text() == rows
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.jsonl"]  # no temporary file left
    run_limited("from qsgrpo.loop import drop_metrics_after", f"drop_metrics_after({str(tmp_path)!r}, 2)",
                limit=1 << 20)
    assert [json.loads(r)["step"] for r in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_a_resume_whose_config_write_fails_leaves_the_run_resumable(tmp_path, monkeypatch):
    import qsgrpo.run as run
    from tests.qsgrpo.test_checkpoint_buffer import stand_in_training

    stand_in_training(monkeypatch)
    overrides = {"out_dir": str(tmp_path / "run"), "evaluate": False, "buffer.backend": "memory"}
    run.run_training(load_config(overrides=overrides))
    saved = (tmp_path / "run" / "config.json").read_text()
    setup = f"""
    import qsgrpo.run as run
    from qsgrpo.config import load_config
    from tests.qsgrpo.test_checkpoint_buffer import stand_in_training

    class Patch:
        setattr = staticmethod(setattr)

    stand_in_training(Patch())
    job = load_config(overrides={overrides!r})
    """
    said = run_limited(setup, "run.run_training(job, resume=True)")
    assert said.startswith("refused")
    assert (tmp_path / "run" / "config.json").read_text() == saved
    assert run.run_training(load_config(overrides=overrides), resume=True)["state"] == "succeeded"
