"""benchmarks/paper_smoke.py end to end on tiny models (the full-size run is a benchmark, not a test)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_smoke_runs_methods_through_the_cli_and_extrapolates(tmp_path):
    out = tmp_path / "smoke.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "paper_smoke.py"), "--profile", "tiny",
                           "--methods", "scr,text-caption,tadp", "--eval-steps", "5", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert set(res["methods"]) == {"scr", "text-caption", "tadp"}
    for name, m in res["methods"].items():
        assert m["status"] == "ok", (name, m.get("error"))
        assert m["frames"] > 0 and m["peak_rss_gib"] > 0.1 and m["cache_bytes_per_frame"] > 0
        assert m["stages"]["seconds_features"] > 0 and m["ms_per_frame_batch1"] > 0
        hours = m["extrapolated_full_run_hours_this_machine"]
        assert hours["total"] >= hours["eval"] > 0
        assert m["counted_params"]["total"] > 0
    assert "textual inversion (once per task)" in res["methods"]["tadp"]["extrapolated_full_run_hours_this_machine"]
    assert res["protocol_paper"]["frames"] == 200  # pen: 2 demos x 100 steps
