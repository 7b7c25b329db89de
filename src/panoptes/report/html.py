"""``panoptes report --html OUT``: the results as one self-contained page, viewable offline.

Per task: the results table (mean score with the report's 95 % t interval over training seeds and
shared scenes per cell, ``panoptes.report.stats``, and each variant's paired difference from ``whole_body`` on the same episode seeds),
the bar chart, and per variant its best and its worst episode as embedded H.264 videos, each linked to
its MLflow run. Everything (chart, videos, style) is inlined as data: nothing is fetched when the page
opens. A small inline script counts the videos the browser could decode and says so at the bottom.
"""

from __future__ import annotations

import base64
import html
import tempfile
import time
from pathlib import Path

from panoptes.errors import MissingFileError
from panoptes.report.render import (
    BASELINE,
    REFERENCE_FIRST,
    REFERENCE_LAST,
    SCENARIO_ORDER,
    _interval,
    _order,
    _runs,
    bar_chart,
)
from panoptes.report.results import RunEpisodes, latest, read_episodes, read_runs
from panoptes.report.stats import Interval, Method, paired_difference


def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def _run_link(ui: str | None, ep: RunEpisodes, text: str) -> str:
    if not ui:
        return html.escape(text)
    url = f"{ui.rstrip('/')}/#/experiments/{ep.experiment_id}/runs/{ep.run.run_id}"
    return f'<a href="{html.escape(url)}">{html.escape(text)}</a>'


def _fmt(iv: Interval) -> str:
    if iv.method is Method.NONE:
        return f"{100 * iv.mean:.1f} <span class=ci>(no interval: one episode)</span>"
    return f"{100 * iv.mean:.1f} <span class=ci>[{100 * iv.low:.1f}, {100 * iv.high:.1f}]</span>"


def _cell(eps: list[RunEpisodes], base: list[RunEpisodes] | None, ui: str | None) -> str:
    if not eps:
        return "<td>–</td>"
    iv = _interval(eps)
    episodes = sum(len(r) for r in _runs(eps)[0])
    note = {Method.EPISODES: ", episodes only" if iv.n_runs == 1 else ", pooled"}.get(iv.method, "")
    parts = [_fmt(iv), f"<div class=n>{iv.n_runs} run(s), {episodes} episodes{note}</div>"]
    if base is not None:
        diff = paired_difference(_runs(eps)[0], _runs(base)[0])
        if diff is not None and diff.method is not Method.NONE:
            sign = "+" if diff.mean >= 0 else ""
            parts.append(f"<div class=diff>Δ vs {BASELINE}: {sign}{100 * diff.mean:.1f} "
                         f"<span class=ci>[{100 * diff.low:.1f}, {100 * diff.high:.1f}]</span> "
                         f"({diff.n_episodes} paired seeds)</div>")  # fmt: skip
    links = " ".join(_run_link(ui, e, f"run {i + 1}") for i, e in enumerate(eps))
    parts.append(f"<div class=runs>{links}</div>")
    return "<td>" + "".join(parts) + "</td>"


def _videos(variant: str, eps: list[RunEpisodes], uri: str, ui: str | None, tmp: Path) -> str:
    import mlflow

    candidates = [(v, k, e) for e in eps for k, v in enumerate(e.scores) if k in e.videos]
    if not candidates:
        return f"<p class=novideo>{html.escape(variant)}: no episode videos were logged with its runs.</p>"
    best = max(candidates, key=lambda c: c[0])
    worst = min(reversed(candidates), key=lambda c: c[0])  # on a tie, another episode than the best
    shown = [("best", best)] + ([("worst", worst)] if worst is not best else [])
    figures = []
    for label, (score, k, e) in shown:
        local = mlflow.artifacts.download_artifacts(run_id=e.run.run_id, artifact_path=e.videos[k], dst_path=str(tmp),
                                                    tracking_uri=uri)  # fmt: skip
        caption = (f"{label}: {e.run.scenario}, episode seed {e.seeds[k]}, score {score:.2f} — "
                   + _run_link(ui, e, "MLflow run"))  # fmt: skip
        figures.append(
            f'<figure><video controls muted loop playsinline preload="metadata" '
            f'src="{_data_uri(Path(local), "video/mp4")}"></video><figcaption>{caption}</figcaption></figure>'
        )
    return f"<div class=variant><h3>{html.escape(variant)}</h3>{''.join(figures)}</div>"


STYLE = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1400px}
table{border-collapse:collapse;margin:12px 0}th,td{border:1px solid #ccc;padding:6px 10px;vertical-align:top}
th{background:#f3f3f3}.ci{color:#666;font-size:90%}.n,.runs,.diff{font-size:80%;color:#555}
.diff{color:#0a5}.variant{display:inline-block;vertical-align:top;margin:0 16px 16px 0}
figure{display:inline-block;margin:0 12px 8px 0}video{max-width:640px;display:block}
figcaption{font-size:85%;color:#444}#status{margin-top:24px;color:#666;font-size:85%}
"""

SCRIPT = """
window.addEventListener('load',function(){var v=document.querySelectorAll('video'),ok=0,done=0;
function fin(){document.getElementById('status').textContent=ok+' of '+v.length+' videos decodable in this browser';
document.body.setAttribute('data-videos-ok',ok);}
if(!v.length){fin();return;}
v.forEach(function(e){function step(good){if(good)ok++;done++;if(done==v.length)fin();}
if(e.readyState>=1){step(e.videoWidth>0);}else{e.addEventListener('loadedmetadata',function(){step(e.videoWidth>0)});
e.addEventListener('error',function(){step(false)});}});});
"""


def _table(task: str, eps: list[RunEpisodes], ui: str | None) -> str:
    """One task's results table: a row per variant, a column per scenario."""
    variants = _order([e.run.variant for e in eps], REFERENCE_FIRST, REFERENCE_LAST)
    scenarios = _order([e.run.scenario for e in eps], known=SCENARIO_ORDER)
    rows = ["<tr><th>variant</th>" + "".join(f"<th>{html.escape(s)}</th>" for s in scenarios) + "</tr>"]
    for v in variants:
        cells = []
        for s in scenarios:
            mine = [e for e in eps if e.run.variant == v and e.run.scenario == s]
            base = [e for e in eps if e.run.variant == BASELINE and e.run.scenario == s]
            paired = base and v != BASELINE and v not in REFERENCE_FIRST + REFERENCE_LAST
            cells.append(_cell(mine, base if paired else None, ui))
        rows.append(f"<tr><th>{html.escape(v)}</th>{''.join(cells)}</tr>")
    return f'<table class=results data-task="{html.escape(task)}">{"".join(rows)}</table>'


def write_html(uri: str, experiment: str, out: str | Path, *, ui: str | None = "http://127.0.0.1:5000") -> Path:
    """Write the page to ``out`` and return its path. ``ui``: the MLflow UI the run links point to."""
    runs = read_runs(uri, experiment)
    if not runs:
        raise LookupError(f"no evaluation runs (tag panoptes.kind=eval) in experiment {experiment!r} at {uri}")
    episodes = read_episodes(uri, latest(runs))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    body = [f"<h1>Simulation results</h1><p>MLflow store <code>{html.escape(uri)}</code>, experiment "
            f"<code>{html.escape(experiment)}</code>; written {time.strftime('%Y-%m-%d %H:%M')}. Scores in %: mean "
            "of the runs' mean episode scores, with a 95 % t interval over the training seeds and the shared "
            "evaluation scenes.</p>"]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for task in sorted({r.task for r in runs}):
            eps = [e for e in episodes if e.run.task == task]
            variants = _order([e.run.variant for e in eps], REFERENCE_FIRST, REFERENCE_LAST)
            body.append(f"<h2>{html.escape(task)}</h2>")
            body.append(_table(task, eps, ui))
            png = bar_chart(runs, Path(tmp) / f"{task}.png", task, eps)
            body.append(f'<img class=chart alt="{html.escape(task)} bar chart" src="{_data_uri(png, "image/png")}">')
            body.append("<h3>Best and worst episode of each variant</h3>")
            for v in variants:
                body.append(_videos(v, [e for e in eps if e.run.variant == v], uri, ui, Path(tmp)))
    page = (f"<!doctype html><html><head><meta charset=utf-8><title>panoptes results</title><style>{STYLE}</style>"
            f"</head><body>{''.join(body)}<p id=status>videos not checked (scripts off)</p>"
            f"<script>{SCRIPT}</script></body></html>")  # fmt: skip
    out.write_text(page, encoding="utf-8")
    return out


def browser_check(page: str | Path, screenshot: str | Path, chromium: str = "chromium") -> dict:
    """Open the page in headless Chromium: take a screenshot and count the videos it could decode.
    -> {"screenshot": path, "videos": in the page, "videos_ok": decodable, "dom": the rendered DOM}."""
    import re
    import shutil
    import subprocess

    exe = shutil.which(chromium)
    if exe is None:
        raise MissingFileError(f"{chromium!r} is not installed: run `make browser-deps` (Debian's chromium package)")
    url = Path(page).resolve().as_uri()
    common = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=8000"]
    subprocess.run([*common, f"--screenshot={Path(screenshot).resolve()}", "--window-size=1400,1800", url],
                   check=True, capture_output=True, timeout=120)  # fmt: skip
    dom = subprocess.run([*common, "--dump-dom", url], check=True, capture_output=True, text=True, timeout=120).stdout
    ok = re.search(r'data-videos-ok="(\d+)"', dom)
    return {"screenshot": Path(screenshot), "videos": dom.count("<video"), "videos_ok": int(ok.group(1)) if ok else 0,
            "dom": dom}  # fmt: skip


def write_ledger_html(
    book,
    out: str | Path,
    episodes: list[RunEpisodes],
    charts: dict[str, Path],
    videos: dict,
    comparisons: list,
    claim: str,
) -> Path:
    """The page ``panoptes report --ledger`` writes beside its Markdown: the table, the bar chart, the
    paper's comparisons (``claim`` above each other row) and each row's best and worst episode. Unlike the MLflow page it links the
    ledger's videos (``<ledger>/videos/``) by relative path instead of inlining them, so the page
    stays small enough to commit; it opens wherever the ledger folder sits beside it. It holds no
    date or path of the machine that built it: the same ledger gives the same page."""
    import os

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(book.root, out.parent)
    body = [f"<h1>Ablation matrix (from the ledger)</h1><p>Ledger <code>{html.escape(rel)}/</code>. Scores in %: "
            "mean over the runs and their episodes, with a 95 % t interval over the training seeds and the shared "
            "evaluation scenes (<code>panoptes.report.stats</code>).</p>"]  # fmt: skip
    for task in sorted({e.run.task for e in episodes}):
        eps = [e for e in episodes if e.run.task == task]
        body.append(f"<h2>{html.escape(task)}</h2>")
        body.append(_table(task, eps, None))
        body.append(f'<img class=chart alt="{html.escape(task)} bar chart" src="{html.escape(charts[task].name)}">')
    if comparisons:
        rows = "".join(
            f"<tr><td>{claim} &gt; {html.escape(c['variant'])}</td><td>{html.escape(c['scenario'])}</td>"
            f"<td>{100 * c['difference'].mean:+.1f} <span class=ci>[{100 * c['difference'].low:+.1f}, "
            f"{100 * c['difference'].high:+.1f}]</span></td><td>{c['runs'][0]} vs {c['runs'][1]}</td>"
            f"<td>{html.escape(c['verdict'])}</td></tr>"
            for c in comparisons
        )
        body.append("<h2>The paper's comparisons</h2><table class=comparisons><tr><th>comparison</th><th>scenario</th>"
                    f"<th>{claim} − variant (pp)</th><th>runs</th><th>verdict</th></tr>{rows}</table>")  # fmt: skip
    body.append("<h2>Best and worst episode of each row</h2>")
    if not videos:
        body.append("<p class=novideo>No row videos in the ledger yet.</p>")
    for variant, entries in videos.items():
        figures = []
        for label, e in entries.items():
            caption = (f"{label}{' and worst' if e.get('both') else ''}: {html.escape(e['cell'])}, "
                       f"{html.escape(e['scenario'])}, episode seed {e['episode_seed']}, score {e['score']:.2f}")  # fmt: skip
            if "missing" in e:
                figures.append(f"<figure><figcaption>{caption}: missing ({html.escape(e['missing'])})</figcaption>"
                               "</figure>")  # fmt: skip
                continue
            src = html.escape(f"{rel}/videos/{e['file']}")
            figures.append(f'<figure><video controls muted loop playsinline preload="metadata" src="{src}"></video>'
                           f"<figcaption>{caption}</figcaption></figure>")  # fmt: skip
        body.append(f"<div class=variant><h3>{html.escape(variant)}</h3>{''.join(figures)}</div>")
    page = (f"<!doctype html><html><head><meta charset=utf-8><title>panoptes ablation matrix</title>"
            f"<style>{STYLE}</style></head><body>{''.join(body)}<p id=status>videos not checked (scripts off)</p>"
            f"<script>{SCRIPT}</script></body></html>")  # fmt: skip
    out.write_text(page, encoding="utf-8")
    return out
