"""The results page and the figures the docs quote: nothing typed by hand.

- ``docs/results.md`` is exactly what ``panoptes bench report`` generates from ``docs/results/*.jsonl``.
- Every figure ``README.md``, ``docs/lessons.md``, ``docs/ablation-cost.md`` and ``docs/benchmarks.md``
  give is among the records. What counts as a figure:
  1. a number written with a unit of measurement (or a list of numbers sharing one: "90.8 and 115.0
     samples/s"): min, h, s, ms, GB, MB, %, x or ×, rad, and the rates steps/s, samples/s, images/s,
     frames/s, episodes/min, GFLOP/s (settings are written another way:
     "probability 0.05", "10 Hz", "45 epochs", "0.04 rad" only as a command-line value in backticks);
  2. every number inside a ``<!-- figures ... -->`` … ``<!-- /figures -->`` block.
  A figure matches a record whose value, baseline, ratio (for x) or target holds the same number at the
  precision written (41.4 matches 41.43; 1.000 matches 1.0), in the same unit (rule 1).
- ``panoptes bench ... --record`` appends records that the page then shows.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from panoptes.lab.bench import records
from panoptes.lab.bench.records import Machine, Record

ROOT = Path(__file__).resolve().parents[1]
UNITS = r"(?:steps/s|samples/s|images/s|frames/s|episodes/min|GFLOP/s|min|ms|GB|MB|h|s|%|x|×|rad)"
NUM = r"\d[\d,]*(?:\.\d+)?"
FIGURE = re.compile(r"(?<![\w.,/-])(" + NUM + r")\s?(" + UNITS + r")(?![\w/²])")
# "90.8 and 115.0 samples/s", "0.62x, 0.67x": the numbers of a list that shares one unit
FIGURE_LIST = re.compile(
    r"(?<![\w.,/-])((?:" + NUM + r"(?:, | and | or ))+)(" + NUM + r")\s?(" + UNITS + r")(?![\w/²])"
)
NUMBER = re.compile(r"(?<![\w.])(\d[\d,]*(?:\.\d+)?)(?![\w.]*\d)")
BLOCK = re.compile(r"<!-- figures.*?-->(.*?)<!-- /figures -->", re.S)
CODE = re.compile(r"`[^`]*`")
SAME_UNIT = {"×": "x"}


def _unit(u: str) -> str:
    return SAME_UNIT.get(u, u)


def _matches(text: str, value: float | None) -> bool:
    if value is None:
        return False
    decimals = len(text.split(".")[1]) if "." in text else 0
    return abs(float(text.replace(",", "")) - value) <= 0.5 * 10**-decimals + 1e-9


def _candidates(recs: list[Record], unit: str | None) -> list[float]:
    """The numbers the records hold in ``unit`` (any unit: None)."""
    out: list[float] = []
    for r in recs:
        if unit is None or _unit(r.unit) == unit:
            out += [v for v in (r.value, r.baseline) if v is not None]
        if r.ratio is not None and unit in (None, "x"):
            out.append(r.ratio)
        for m in FIGURE.finditer(r.target or ""):
            if unit is None or _unit(m.group(2)) == unit:
                out.append(float(m.group(1).replace(",", "")))
    return out


def quoted_figures(text: str) -> list[tuple[str, str | None, str]]:
    """(number, unit or None for a marked block, context) for every figure in ``text`` (the rule above)."""
    found = []
    for line in CODE.sub("", BLOCK.sub("", text)).splitlines():
        found += [(m.group(1), _unit(m.group(2)), line.strip()) for m in FIGURE.finditer(line)]
        for m in FIGURE_LIST.finditer(line):
            found += [(n, _unit(m.group(3)), line.strip()) for n in re.findall(NUM, m.group(1))]
    for block in BLOCK.findall(text):
        for line in CODE.sub("", block).splitlines():
            found += [(m.group(1), None, line.strip()) for m in NUMBER.finditer(line)]
    return found


def unmatched(text: str, recs: list[Record]) -> list[str]:
    return [
        f"{number} {unit or ''} in: {context}"
        for number, unit, context in quoted_figures(text)
        if not any(_matches(number, v) for v in _candidates(recs, unit))
    ]


def test_the_results_page_is_what_the_records_generate():
    recs = records.read_all(ROOT / "docs" / "results")
    assert len(recs) > 50
    page = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert page == records.render(recs), "docs/results.md is stale: run `make results` and commit it"


MATRIX = "docs/results/sweep-matrix"


def test_the_sweep_matrix_page_is_what_its_ledger_gives(tmp_path, monkeypatch):
    """docs/results/sweep-matrix.md and .html are ``panoptes report --ledger docs/results/sweep-matrix``:
    rebuilt from a copy of the ledger they come out byte for byte the same."""
    import shutil

    from panoptes.report.ledger import write_ledger_report

    shutil.copytree(ROOT / MATRIX, tmp_path / MATRIX)
    monkeypatch.chdir(tmp_path)
    written = write_ledger_report(Path(MATRIX))
    for what in ("markdown", "html"):
        committed = ROOT / written[what]
        assert written[what].read_text() == committed.read_text(), (
            f"{committed.relative_to(ROOT)} is not what its ledger gives: run `panoptes report --ledger {MATRIX}`"
        )


@pytest.mark.parametrize("doc", ["README.md", "docs/lessons.md", "docs/ablation-cost.md", "docs/benchmarks.md"])
def test_every_figure_the_docs_give_is_a_record(doc):
    recs = records.read_all(ROOT / "docs" / "results")
    text = (ROOT / doc).read_text(encoding="utf-8")
    assert quoted_figures(text), f"{doc} quotes no figure: the rule finds nothing"
    missing = unmatched(text, recs)
    assert not missing, f"{doc} quotes figures no record holds (add a record, or fix the text):\n" + "\n".join(missing)


def test_the_readme_is_a_short_guide():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 210, len(lines)
    wide = [i + 1 for i, line in enumerate(lines) if len(line) > 120]
    assert not wide, f"README lines wider than 120 characters: {wide}"
    text = "\n".join(lines)
    history = re.findall(r"(?i)\bsessions?\b|\bissue \d+|\blent\b|\.\./shared", text)
    assert not history, f"the README tells how it was made: {history}"


def _record(**kw) -> Record:
    base = dict(figure="f", value=41.43, unit="min", command="make demo", date="2026-12-18", commit="abc",
                machine=Machine(cpu="AMD EPYC", amx=False, cores=2, threads=2), load_avg="1.0", quiet=True)  # fmt: skip
    return Record(**{**base, **kw})


def test_the_figure_rule_catches_a_number_typed_by_hand():
    recs = [_record(), _record(figure="g", value=83.8, unit="samples/s", baseline=143.3, ratio=0.59)]
    text = "It took 41.4 min; 83.8 samples/s (0.59x) against 143.3 samples/s. Blink p 0.05 at 10 Hz."
    assert unmatched(text, recs) == []
    assert unmatched("83.8 and 99.9 samples/s", recs) == ["99.9 samples/s in: 83.8 and 99.9 samples/s"]
    assert unmatched("It took 41.5 min.", recs) == ["41.5 min in: It took 41.5 min."]
    assert unmatched("83.8 min", recs)  # the right number in the wrong unit is not the figure
    block = "<!-- figures -->\n| policy | 0.812 |\n<!-- /figures -->"
    assert unmatched(block, recs) == ["0.812  in: | policy | 0.812 |"]
    assert unmatched("`--action-noise 0.04` and 45 epochs", recs) == []


def test_a_record_round_trips_and_refuses_bad_fields(tmp_path):
    r = _record(target="<= 25 min", met=False, note="n")
    path = tmp_path / "r.jsonl"
    records.append(path, [r, r])
    assert records.read(path) == [r, r]
    with pytest.raises(ValueError, match="YYYY-MM-DD"):
        _record(date="18.12.2026")
    with pytest.raises(ValueError, match="without a target"):
        _record(met=True)
    path.write_text('{"figure": "f"}\n')
    from panoptes.errors import DataError

    with pytest.raises(DataError, match="r.jsonl:1"):
        records.read(path)


def test_the_page_groups_by_machine_with_the_same_run_ratios_first():
    epyc = Machine(cpu="AMD EPYC", amx=False, cores=2, threads=1)
    xeon = Machine(cpu="Intel Xeon", amx=True, cores=2, threads=2)
    page = records.render([
        _record(figure="plain", machine=epyc),
        _record(figure="with ratio", machine=epyc, baseline=80.0, ratio=1.9, baseline_label="naive"),
        _record(figure="on the xeon", machine=xeon),
    ])  # fmt: skip
    assert page.index("## AMD EPYC, no AMX, 2 cores") < page.index("## Intel Xeon, AMX, 2 cores")
    epyc_part = page[page.index("## AMD EPYC") : page.index("## Intel Xeon")]
    assert epyc_part.index("### Same-run ratios") < epyc_part.index("with ratio") < epyc_part.index("### Figures")
    assert epyc_part.index("### Figures") < epyc_part.index("plain") and "on the xeon" not in epyc_part


def test_bench_record_appends_what_the_run_printed(tmp_path, capsys, monkeypatch):
    import datetime as dt
    import sys

    from panoptes.cli.main import build_parser

    out = tmp_path / "fk.jsonl"
    argv = ["bench", "fk", "--baseline", "--repeats", "2", "--configs", "20", "--record", str(out)]
    monkeypatch.setattr(sys, "argv", ["panoptes", *argv])  # as the console script sees it
    args = build_parser().parse_args(argv)
    assert args.func(args) == 0
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    recs = records.read(out)
    assert len(recs) == len(printed) >= 2
    assert [r.value for r in recs] == [p["median"] for p in printed]
    batched = next(r for r in recs if "(batched)" in r.figure)
    per_config = next(p for p in printed if p.get("variant") == "per-config")
    assert batched.ratio and batched.baseline == per_config["median"]
    assert batched.command == "panoptes bench fk --baseline --repeats 2 --configs 20"  # without --record
    assert batched.date == dt.date.today().isoformat() and batched.source == "measured"
    assert batched.commit == records.git_commit() and batched.machine.cpu == records.cpu_model()
    assert batched.quiet in (True, False) and batched.machine.threads == printed[0]["threads"]
    assert "bench fk: seconds_per_config (batched)" in records.render(recs)
