"""``bench report``: one static HTML page of what ``results/`` holds for a profile.

Every grid with records (its table, each method against SCR, the comparison with the paper where the
paper has numbers, per-task bar charts with CIs, learning and loss curves), the profile's figures in
``results/figures/<profile>/``, the probe table when ``results/probe/`` holds one, attention figures where
they exist, and the provenance of the records
(commits, package versions, machines).  Everything is built from the records at call time, the same way
``bench table`` builds it; images are PNG files in ``<page>_files/`` beside the page, so the folder can be
copied or served as is.  No JavaScript, no network.
"""
from __future__ import annotations

import html
import re
import shutil
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable

import pandas as pd

from bench.errors import UserError
from bench.io import write_text

#: Where other commands leave figures that the report shows when present: attention maps, and figures of
#: a profile (``bench figure``: ``results/figures/<profile>/``).
ATTENTION_DIRS = ("figures/attention", "attention")
FIGURES_DIR = "figures"
PROBE_DIR = "probe"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".svg")

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1800px; padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; } h2 { margin-top: 2em; border-bottom: 1px solid #ccc; } h3 { font-size: 1.05em; }
table { border-collapse: collapse; font-size: 0.82em; margin: 0.6em 0; }
th, td { border: 1px solid #ddd; padding: 2px 6px; white-space: nowrap; } th { background: #f3f3f3; }
.scroll { overflow-x: auto; }
td.r, th.r { text-align: right; } td.c, th.c { text-align: center; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption, .note { font-size: 0.85em; color: #555; } li.sub { margin-left: 2em; list-style: circle; }
.warn { background: #fff6e0; border-left: 4px solid #e0a000; padding: 0.4em 0.8em; }
"""


# --- Markdown (the subset bench's renderers write) -> HTML ---------------------------------------------------
def _inline(text: str) -> str:
    out = html.escape(text, quote=False)
    return re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", out)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def markdown_html(text: str) -> str:
    """Pipe tables, ``- `` bullets (two-space indent: nested), bold, paragraphs: what ``bench table`` and
    the probe write.  Everything else is escaped text."""
    out: list[str] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("|"):
            block = []
            while i < len(lines) and lines[i].startswith("|"):
                block.append(lines[i])
                i += 1
            out.append(_table_html(block))
            continue
        if line.lstrip().startswith("- "):
            items = []
            while i < len(lines) and lines[i].lstrip().startswith("- "):
                attr = ' class="sub"' if lines[i].startswith("  ") else ""
                items.append(f"<li{attr}>{_inline(lines[i].lstrip()[2:])}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
            continue
        if line.strip():
            out.append(f"<p>{_inline(line)}</p>")
        i += 1
    return "\n".join(out)


def _table_html(block: list[str]) -> str:
    header = _cells(block[0])
    align = [""] * len(header)
    body = block[1:]
    if body and re.fullmatch(r"\|?\s*:?-+:?\s*(\|\s*:?-+:?\s*)*\|?", body[0].strip()):
        align = ["c" if a.startswith(":") and a.endswith(":") else ("r" if a.endswith(":") else "")
                 for a in _cells(body[0])]
        body = body[1:]

    def cls(j: int) -> str:
        return f' class="{align[j]}"' if j < len(align) and align[j] else ""

    rows = ["<tr>" + "".join(f"<th{cls(j)}>{_inline(c)}</th>" for j, c in enumerate(header)) + "</tr>"]
    rows += ["<tr>" + "".join(f"<td{cls(j)}>{_inline(c)}</td>" for j, c in enumerate(_cells(r))) + "</tr>" for r in body]
    return '<div class="scroll"><table>' + "".join(rows) + "</table></div>"


def frame_html(df: pd.DataFrame) -> str:
    return '<div class="scroll">' + df.to_html(index=False, escape=True, na_rep="\u2013", border=0) + "</div>"


# --- pieces --------------------------------------------------------------------------------------------------
def _figure(src: str, caption: str) -> str:
    return (f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _grid_section(grid, frame: pd.DataFrame, results_dir: Path, profile: str, files: Path) -> str:
    from bench.figures import write_bars, write_learning_curves
    from bench.tables import build_table, compare_markdown, has_paired, paired_markdown, to_markdown

    table = build_table(grid, results_dir, profile, frame=frame)
    parts = [f'<h2 id="{grid.name}">{html.escape(grid.title)}</h2>',
             markdown_html(to_markdown(table))]
    if has_paired(table):
        parts += ["<h3>Against SCR (paired)</h3>", markdown_html(paired_markdown(table))]
    bars = write_bars(table, files / f"{grid.name}_bars.png")
    if bars is not None:
        parts.append(_figure(f"{files.name}/{bars.name}", f"{grid.name}: per-task means with 95% CIs"))
    curves = write_learning_curves(grid, results_dir, profile, frame=frame, out_dir=files)
    if curves is not None:
        parts.append(_figure(f"{files.name}/{curves.name}", f"{grid.name}: evaluation metric over training"))
        loss = curves.with_name(f"{grid.name}_loss.png")
        if loss.exists():
            parts.append(_figure(f"{files.name}/{loss.name}", f"{grid.name}: behaviour-cloning loss per epoch"))
    try:
        compare = compare_markdown(table)
    except UserError:  # the paper has no numbers for this grid
        compare = ""
    if compare:
        parts += ["<details><summary>Beside the paper's numbers</summary>", markdown_html(compare), "</details>"]
    return "\n".join(parts)


def _probe_section(results_dir: Path, files: Path) -> str:
    """The probe's tables and figures: ``results/probe`` (every encoder) and each of its sub-probes
    (``results/probe/<rows>``: the twins over seeds, Theia's teachers), figures copied beside the page."""
    root = results_dir / PROBE_DIR
    if not root.is_dir():
        return ""
    parts = []
    for folder in [root, *sorted(p for p in root.iterdir() if p.is_dir())]:
        parts += _probe_folder(folder, root, files)
    if not parts:
        return ""
    return "\n".join(['<h2 id="probe">Probe</h2>', f'<p class="note">From {html.escape(str(root))}.</p>'] + parts)


def _probe_folder(folder: Path, root: Path, files: Path) -> list[str]:
    name = "" if folder == root else f"{folder.name}/"
    parts = []
    md = {p.stem: p for p in sorted(folder.glob("*.md"))}
    for path in md.values():
        parts += [f"<h3>{html.escape(name + path.name)}</h3>", markdown_html(path.read_text())]
    for path in sorted(folder.glob("*.csv")):
        if path.stem in md:  # the same table, already shown formatted
            continue
        try:
            df = pd.read_csv(path)
        except (OSError, ValueError, pd.errors.ParserError) as e:
            parts.append(f'<p class="warn">{html.escape(name + path.name)}: unreadable ({html.escape(str(e))})</p>')
            continue
        parts += [f"<h3>{html.escape(name + path.name)}</h3>", frame_html(df)]
    sub = "/".join(["probe", *folder.relative_to(root).parts])
    return parts + _copied_figures(files, sub, [(p, p.name, f"probe {name}{p.name}") for p in _images_in(folder)])


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES) \
        if folder.is_dir() else []


def _copied_figures(files: Path, sub: str, images: list[tuple[Path, str, str]]) -> list[str]:
    """Each (source, name, caption) copied into the page's ``files/<sub>/`` and shown as a figure from there."""
    if not images:
        return []
    target = files / sub
    target.mkdir(parents=True, exist_ok=True)
    parts = []
    for path, name, caption in images:
        shutil.copyfile(path, target / name)
        parts.append(_figure(f"{files.name}/{sub}/{name}", caption))
    return parts


def _attention_images(results_dir: Path, profile: str) -> list[Path]:
    """Attention figures of this profile (named ``<profile>-...``) or of no known profile."""
    from bench.profiles import PROFILES

    out = []
    for sub in ATTENTION_DIRS:
        folder = results_dir / sub
        if not folder.is_dir():
            continue
        for path in sorted(folder.rglob("*")):
            if path.suffix.lower() not in IMAGE_SUFFIXES or not path.is_file():
                continue
            other = [p for p in PROFILES if p != profile and path.name.startswith(f"{p}-")]
            if not other:
                out.append(path)
    return out


def _attention_section(results_dir: Path, profile: str, files: Path) -> str:
    images = _attention_images(results_dir, profile)
    if not images:
        return ""
    return "\n".join(['<h2 id="attention">Attention</h2>'] + _copied_figures(
        files, "attention", [(p, f"{i:03d}-{p.name}", str(p.relative_to(results_dir))) for i, p in enumerate(images)]))


def _figures_section(results_dir: Path, profile: str, files: Path) -> str:
    images = _images_in(results_dir / FIGURES_DIR / profile)
    if not images:
        return ""
    return "\n".join(['<h2 id="figures">Figures</h2>'] + _copied_figures(
        files, "figures", [(p, p.name, str(p.relative_to(results_dir))) for p in images]))


def _counts(values: Iterable[str]) -> str:
    c = Counter(values)
    return "; ".join(f"{v} ({n})" for v, n in c.most_common())


def provenance_frame(records: list[dict]) -> pd.DataFrame:
    """What the records say they ran on: one row per item, each distinct value with its record count."""
    rows = [("records", _counts(r["status"] for r in records)),
            ("git commit", _counts(str(r.get("git_commit", "")) for r in records))]
    packages = sorted({k for r in records for k in (r.get("versions") or {})})
    rows += [(f"version: {p}", _counts(str((r.get("versions") or {}).get(p, "not recorded")) for r in records))
             for p in packages]
    keys = sorted({k for r in records for k in (r.get("machine") or {})})
    rows += [(f"machine: {k}", _counts(str((r.get("machine") or {}).get(k, "not recorded")) for r in records))
             for k in keys]
    rows.append(("torch threads", _counts(str(r.get("torch_threads", "not recorded")) for r in records)))
    seconds = sum(float((r.get("timings") or {}).get("seconds_total") or 0) for r in records)
    rows.append(("run time, summed", f"{seconds / 3600:.2f} h ({seconds:.0f} s)"))
    return pd.DataFrame(rows, columns=["item", "values (records)"])


# --- the page ------------------------------------------------------------------------------------------------
def default_out(results_dir: str | Path) -> Path:
    return Path(results_dir) / "report" / "index.html"


def build_report(results_dir: str | Path = "results", profile: str = "tiny", out: str | Path | None = None) -> Path:
    """Write the page (and its ``<stem>_files/`` images) and return its path."""
    from bench.grids import GRIDS
    from bench.tables import records_frame

    results_dir = Path(results_dir)
    out = Path(out) if out else default_out(results_dir)
    frame = records_frame(results_dir, profile)
    if frame.empty:
        raise UserError(f"no records of profile {profile!r} under {results_dir / 'runs' / profile}",
                        f"run some first, e.g. `make table1` or `bench sweep table1 --profile {profile}`")
    files = out.parent / f"{out.stem}_files"
    if files.is_dir():  # this page's own images: stale ones would be shown nowhere but kept forever
        for old in files.rglob("*"):
            if old.is_file() and old.suffix.lower() in IMAGE_SUFFIXES:
                old.unlink()
    files.mkdir(parents=True, exist_ok=True)

    sections, toc, empty = [], [], []
    for grid in GRIDS:
        sub = frame[frame["method"].isin(grid.methods) & frame["task"].isin(grid.tasks)]
        if sub.empty:
            empty.append(grid.name)
            continue
        sections.append(_grid_section(grid, sub, results_dir, profile, files))
        toc.append((grid.name, grid.title))
    for key, title, text in (("figures", "Figures", _figures_section(results_dir, profile, files)),
                             ("probe", "Probe", _probe_section(results_dir, files)),
                             ("attention", "Attention", _attention_section(results_dir, profile, files))):
        if text:
            sections.append(text)
            toc.append((key, title))
    records = list(frame["record"])
    dirty = sum(str(r.get("git_commit", "")).endswith("-dirty") for r in records)
    warn = (f'<p class="warn">{dirty} record(s) ran from a working tree with uncommitted changes (commit '
            "ending in -dirty): the commit alone does not say what code produced them.</p>") if dirty else ""
    sections.append('<h2 id="provenance">Provenance</h2>'
                    '<p class="note">From the records: every distinct value with the number of records that '
                    "carry it.</p>" + warn + frame_html(provenance_frame(records)))
    toc.append(("provenance", "Provenance"))

    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    head = (f"<h1>orca-bench report: profile {html.escape(profile)}</h1>"
            f'<p class="note">Built by <code>bench report --profile {html.escape(profile)}</code> on {stamp} from '
            f"{len(records)} records under {html.escape(str(results_dir / 'runs' / profile))}. Every number is "
            "computed from those records; the paper's numbers come only from results/paper.</p>"
            "<ul>" + "".join(f'<li><a href="#{k}">{html.escape(t)}</a></li>' for k, t in toc) + "</ul>")
    if empty:
        head += f'<p class="note">No records yet for: {html.escape(", ".join(empty))}.</p>'
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>orca-bench report ({html.escape(profile)})</title><style>{CSS}</style></head>\n<body>\n"
            + head + "\n" + "\n".join(sections) + "\n</body></html>\n")
    write_text(out, page)
    return out
