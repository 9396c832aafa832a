"""The notebooks in a real browser (scripts/jupyterlab_check.py): JupyterLab in headless
Chromium. Skipped where Debian's Chromium is not installed (``apt-get install chromium``)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("jupyterlab_check",
                                              ROOT / "scripts" / "jupyterlab_check.py")
check = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check)

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(check.chromium() is None, reason="no Chromium")]


def _run(tmp_path, *skip):
    out = tmp_path / "browser"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "jupyterlab_check.py"),
                           "--out", str(out), "--skip", *skip], capture_output=True, text=True,
                          timeout=900)
    report = json.loads((out / "report.json").read_text())
    return proc, report


def test_opening_and_closing_every_notebook_changes_no_file(tmp_path):
    proc, report = _run(tmp_path, "executed", "widget")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert len(report["open_close"]) == len(list((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb")))
    assert not any(r["file_changed"] or r["marked_modified"] for r in report["open_close"])


@pytest.mark.skipif(not (ROOT / "policies" / "stacking" / "small" / "card.json").exists(),
                    reason="no shipped policies")
def test_the_watch_widget_shows_a_video_in_the_browser(tmp_path):
    proc, report = _run(tmp_path, "open_close", "executed")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert report["widget"]["video_shown"] and "dagger on 'ab cd'" in report["widget"]["printed"]
    assert Path(report["widget"]["screenshot"]).stat().st_size > 10_000
