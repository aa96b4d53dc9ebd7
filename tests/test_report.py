"""``bench report`` from a few real committed tiny records: the page's content, and the page opened in a real
headless Chromium (Debian's ``chromium``; scripts/ensure_chromium.sh installs it) with every image loaded."""
from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from bench.cli import main
from bench.report import build_report, markdown_html

REPO = Path(__file__).resolve().parent.parent
RUNS = REPO / "results" / "runs" / "tiny"
# MetaWorld tasks are in Table 1 only: one grid's figures keep the test fast.
COPIED = [f"metaworld/drawer-open/{m}/seed{s}.json" for m in ("clip", "vc1", "scr", "orca") for s in (0, 1)] + \
         ["metaworld/hammer/scr/seed0.json", "metaworld/hammer/coop/seed0.json"]
BROWSER = next((shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)
# Runs after the page's load event (every image loaded or failed) and writes what it saw into the DOM.
CHECK = """<script>
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var out = document.createElement("pre");
  out.id = "check";
  out.textContent = JSON.stringify({
    title: document.title, h1: (document.querySelector("h1") || {}).textContent || "",
    tables: document.querySelectorAll("table").length,
    images: imgs.map(function (i) { return {src: i.getAttribute("src"), complete: i.complete, width: i.naturalWidth}; })
  });
  document.body.appendChild(out);
});
</script>"""


def _png(path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1], [1, 0])
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=40)
    plt.close(fig)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    for rel in COPIED:
        target = root / "runs" / "tiny" / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(RUNS / rel, target)
    (root / "probe").mkdir()
    (root / "probe" / "probe.csv").write_text("encoder,task,r2\nsd15,drawer-open,0.42\nclip,drawer-open,0.31\n")
    _png(root / "probe" / "probe.png")
    (root / "probe" / "twins").mkdir()  # a sub-probe (`bench probe --out results/probe/twins`)
    (root / "probe" / "twins" / "probe.md").write_text("| encoder | r2 |\n|--|--|\n| siglip | 0.391 |\n")
    _png(root / "probe" / "twins" / "probe.png")
    _png(root / "figures" / "attention" / "tiny-drawer-open-orca-seed0.png")
    _png(root / "figures" / "attention" / "paper-pen-orca-seed0.png")  # another profile's: not shown
    _png(root / "figures" / "tiny" / "fig3a.png")
    _png(root / "figures" / "paper" / "fig3a.png")
    return root


@pytest.fixture(scope="module")
def page(results):
    return build_report(results, "tiny", results / "report" / "index.html")


def test_the_page_holds_every_part(results, page):
    text = page.read_text()
    assert "<h1>orca-bench report: profile tiny</h1>" in text and f"from {len(COPIED)} records" in text
    assert 'id="table1"' in text and "Against SCR (paired)" in text and "Beside the paper" in text
    assert "ViT-L/16\u00b9" in text and "the runs used ViT-L/14" in text  # Backbone footnote from records
    assert "not the paper&#x27;s numbers" in text or "not the paper's numbers" in text
    assert "<td>0.42</td>" in text and 'id="probe"' in text
    assert "twins/probe.md" in text and "<td>0.391</td>" in text  # sub-probes too, with their figures
    assert 'src="index_files/probe/probe.png"' in text and 'src="index_files/probe/twins/probe.png"' in text
    assert "tiny-drawer-open-orca-seed0.png" in text and "paper-pen-orca-seed0.png" not in text
    assert 'id="figures"' in text and "figures/tiny/fig3a.png" in text and "figures/paper/" not in text
    commit = json.loads((RUNS / COPIED[0]).read_text())["git_commit"]
    assert 'id="provenance"' in text and commit in text and "mujoco" in text
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert len(srcs) >= 4 and all((page.parent / html.unescape(s)).stat().st_size > 0 for s in srcs)
    assert "No records yet for: table2" in text  # grids without records are named, not drawn


def _dump_dom(path: Path, tmp_path: Path) -> dict:
    out = subprocess.run([BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          f"--user-data-dir={tmp_path / 'chromium-profile'}", "--virtual-time-budget=10000",
                          "--dump-dom", path.as_uri()], capture_output=True, text=True, timeout=120)
    found = re.search(r'<pre id="check">(.*?)</pre>', out.stdout, re.S)
    assert found, f"no check result in the DOM (rc {out.returncode}): {out.stderr[-2000:]}"
    return json.loads(html.unescape(found.group(1)))


@pytest.mark.skipif(BROWSER is None, reason="chromium not installed (bash scripts/ensure_chromium.sh)")
def test_the_page_renders_in_chromium_with_every_image_loaded(page, tmp_path):
    checked = page.with_name("checked.html")  # beside the page: the same relative image paths
    checked.write_text(page.read_text().replace("</body>", CHECK + "</body>"))
    seen = _dump_dom(checked, tmp_path)
    assert seen["title"] == "orca-bench report (tiny)" and seen["h1"] == "orca-bench report: profile tiny"
    assert seen["tables"] >= 4  # table1, its paired table, the probe, provenance
    assert len(seen["images"]) == page.read_text().count("<img ") >= 4
    bad = [i for i in seen["images"] if not (i["complete"] and i["width"] > 0)]
    assert not bad, bad


@pytest.mark.skipif(BROWSER is None, reason="chromium not installed (bash scripts/ensure_chromium.sh)")
def test_the_browser_check_sees_a_broken_image(page, tmp_path):
    broken = page.with_name("broken.html")
    broken.write_text(page.read_text().replace("</body>", '<img src="index_files/missing.png">' + CHECK + "</body>"))
    seen = _dump_dom(broken, tmp_path)
    assert [i["src"] for i in seen["images"] if i["width"] == 0] == ["index_files/missing.png"]


def test_cli_and_its_errors(tmp_path, capsys):
    rel = "metaworld/hammer/scr/seed0.json"  # one record: only table1 has anything to show
    (tmp_path / "runs" / "tiny" / rel).parent.mkdir(parents=True)
    shutil.copyfile(RUNS / rel, tmp_path / "runs" / "tiny" / rel)
    out = tmp_path / "r" / "page.html"
    assert main(["report", "--results-dir", str(tmp_path), "--out", str(out)]) == 0
    assert out.exists() and (tmp_path / "r" / "page_files" / "table1_bars.png").exists()
    assert str(out) in capsys.readouterr().out
    assert main(["report", "--results-dir", str(tmp_path / "nothing")]) == 2
    assert "no records of profile 'tiny'" in capsys.readouterr().err
    assert main(["report", "--profile", "tinyy", "--results-dir", str(tmp_path)]) == 2


def test_markdown_subset():
    got = markdown_html("**T** a <b>\n\n| A | B |\n|:--|--:|\n| **1** | 2 |\n\n- x\n  - y\n")
    assert got.startswith("<p><b>T</b> a &lt;b&gt;</p>")
    assert '<th>A</th><th class="r">B</th>' in got and '<td><b>1</b></td><td class="r">2</td>' in got
    assert '<ul><li>x</li><li class="sub">y</li></ul>' in got
