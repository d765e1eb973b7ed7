"""report.html in headless Chromium: loads without JS errors, every image decodes, clicks and keys switch.

The page's own self-test (``report.html#selftest``) dispatches real click and
key events on the first comparison and writes what it saw into
``<pre id="selftest">``, which ``chromium --dump-dom`` hands back.
"""
from __future__ import annotations

import html
import json
import re
import subprocess
from pathlib import Path

import pytest

from lbf import methods as methods_mod
from lbf.evaluate.config import EvaluateConfig
from lbf.evaluate.report import build_report
from lbf.evaluate.runner import run_evaluation

from test_evaluate import make_dataset  # the fixture registers test_evaluate:Boom by name

pytestmark = pytest.mark.browser

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--virtual-time-budget=5000"]


def _chromium(chromium: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    profile.mkdir(parents=True, exist_ok=True)
    return subprocess.run([chromium, *FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=180)


def _selftest(chromium: str, page: Path, profile: Path) -> dict:
    proc = _chromium(chromium, profile, "--dump-dom", page.as_uri() + "#selftest")
    m = re.search(r'<pre id="selftest" data-done="1">(.*?)</pre>', proc.stdout, re.S)
    assert m, f"self-test did not finish (rc {proc.returncode}); stderr tail: {proc.stderr[-500:]}"
    return json.loads(html.unescape(m.group(1)))


@pytest.fixture
def report(tmp_path, monkeypatch):
    monkeypatch.setitem(methods_mod.METHODS, "boom", "test_evaluate:Boom")
    ds = make_dataset(tmp_path / "data")
    cfg = EvaluateConfig(data=str(ds.root), out=str(tmp_path / "report"), methods=("noisy", "oidn", "boom"),
                         spp=(4, 8), border=4, equal_time_peer="oidn", progress=False)
    return build_report(run_evaluation(cfg))


def test_report_loads_and_switches(report, tmp_path, chromium_path):
    page_text = report.read_text()
    n_img = page_text.count("<img ")
    result = _selftest(chromium_path, report, tmp_path / "profile1")
    assert result["errors"] == []
    assert result["images"] == n_img and result["images_loaded"] == n_img  # every embedded PNG decodes
    assert n_img == 2 + 4 * 7  # two plots; 4 viewers x (reference, noisy, oidn, equal_time + 3 heat maps)
    assert result["tables"] == 9 and result["table_rows"] > 0
    assert result["viewers"] == 4 and result["buttons"] == 4
    # initial view: the noisy input; click "reference"; right arrow -> noisy; 'e' button -> its heat map;
    # key 1 -> the reference (which has no heat map, so its image).
    assert result["before"] == "noisy:image"
    assert result["clicked"] == "reference" and result["after_click"] == "reference:image"
    assert result["after_right"] == "noisy:image"
    assert result["after_error"] == "noisy:error"
    assert result["after_key1"] == "reference:image"
    assert result["zoom_pixels"] > 0  # the zoom canvas was drawn

    shot = tmp_path / "report.png"
    proc = _chromium(chromium_path, tmp_path / "profile2", "--window-size=1200,1600", f"--screenshot={shot}",
                     report.as_uri())
    assert shot.exists() and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", proc.stderr[-500:]
    print(f"report screenshot: {shot}")


def test_selftest_sees_script_errors(report, tmp_path, chromium_path):
    """Control: the same page with a throwing script must report it (the check above can fail)."""
    broken = report.with_name("broken.html")
    broken.write_text(report.read_text().replace("</body>", "<script>throw new Error('injected failure')</script>"
                                                             "</body>"))
    result = _selftest(chromium_path, broken, tmp_path / "profile3")
    assert any("injected failure" in e for e in result["errors"])
