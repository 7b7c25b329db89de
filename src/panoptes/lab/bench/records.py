"""Result records: every figure the README and the docs quote, one JSON line each under ``docs/results/``.

A record holds the figure (what was measured, its value and unit), the target and whether it was
met, the baseline measured in the same run and the ratio to it where there is one, the command, the
date and git commit, the machine (CPU model, AMX or not, cores, threads), the load average and
whether the machine was quiet. ``panoptes bench ... --record`` appends the records a run produced;
``panoptes bench report`` (``make results``) writes ``docs/results.md`` from all of them, grouped by
machine, the same-run ratios first. Nothing on that page is typed by hand.

A field that was not known when a figure was taken is ``"unknown"`` (text) or ``null``, never a guess.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from panoptes.errors import DataError

UNKNOWN = "unknown"
RESULTS_DIR = Path("docs/results")
RESULTS_PAGE = Path("docs/results.md")
DEFAULT_FILE = "bench.jsonl"  # where ``--record`` appends unless it names a file
QUIET_OTHERS_CORES = 0.3  # other processes' use, in cores, under which a machine counts as quiet
_DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


@dataclass(frozen=True, kw_only=True)
class Machine:
    cpu: str  # the CPU model as /proc/cpuinfo names it
    amx: bool | None  # AMX-BF16 tiles (bf16 is fast only with them); None: not known
    cores: int | None  # CPUs this process could use
    threads: int | None  # torch threads the figure ran with

    def __post_init__(self) -> None:
        if not self.cpu:
            raise ValueError(f"Machine.cpu must name the CPU model or be {UNKNOWN!r}")
        for name in ("cores", "threads"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"Machine.{name} must be >= 1 or null, got {v}")

    @property
    def label(self) -> str:
        """The machine a group of figures on the results page belongs to (threads are per figure)."""
        amx = {True: "AMX", False: "no AMX", None: "AMX unknown"}[self.amx]
        cores = f"{self.cores} cores" if self.cores else "cores unknown"
        return f"{self.cpu}, {amx}, {cores}"


@dataclass(frozen=True, kw_only=True)
class Record:
    figure: str  # what was measured, in words: "make demo, total wall time"
    value: float
    unit: str  # "min", "s", "ms", "samples/s", "GB", "%", "x", "score", ...
    command: str
    date: str  # YYYY-MM-DD
    commit: str  # the git commit measured (or "unknown")
    machine: Machine
    load_avg: str  # the 1-minute load average, or a range "2.3-4.7", or "unknown"
    quiet: bool | None  # nothing else ran on the machine; None: not known
    target: str | None = None  # "<= 25 min"
    met: bool | None = None
    baseline: float | None = None  # the naive path (or the quiet run), same run, same unit
    baseline_label: str | None = None  # what the baseline is
    ratio: float | None = None  # value against baseline, as the figure reads it ("5.1x faster")
    note: str = ""
    source: str = "measured"  # "measured": written by --record; "seeded": transcribed from the docs' text
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.figure or not self.unit or not self.command:
            raise ValueError(f"a record needs a figure, a unit and a command: {self.figure!r}")
        if not _DATE.fullmatch(self.date):
            raise ValueError(f"record {self.figure!r}: date must be YYYY-MM-DD, got {self.date!r}")
        if self.met is not None and self.target is None:
            raise ValueError(f"record {self.figure!r}: 'met' without a target")
        if self.source not in ("measured", "seeded"):
            raise ValueError(f"record {self.figure!r}: source must be 'measured' or 'seeded', got {self.source!r}")

    def to_json(self) -> str:
        return json.dumps(asdict(self), ensure_ascii=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Record:
        return cls(**{**d, "machine": Machine(**d["machine"])})


# ---- the machine, now --------------------------------------------------------------------------------


def cpu_model() -> str:
    from panoptes.cpu import cpu_model as model

    return model() or UNKNOWN


def machine(threads: int | None = None) -> Machine:
    """This machine: the CPU model, AMX (``panoptes.cpu``), the usable cores and ``threads``."""
    from panoptes.cpu import has_amx_bf16
    from panoptes.threads import usable_cpus

    return Machine(cpu=cpu_model(), amx=has_amx_bf16(), cores=len(usable_cpus()), threads=threads)


def others_cores() -> float:
    """What other processes use of this process's CPUs now, in cores (a short sample)."""
    from panoptes.threads import free_cores

    usable, free = free_cores()
    return max(0.0, usable - free)


def git_commit(root: str | os.PathLike = ".") -> str:
    """The commit checked out at ``root`` (with ``-dirty`` when tracked files differ), or "unknown"."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return UNKNOWN
    return head + ("-dirty" if dirty else "") if head else UNKNOWN


def load_avg() -> str:
    return f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else UNKNOWN


# ---- from a bench figure ---------------------------------------------------------------------------------


def from_bench(
    fig: dict[str, Any], *, command: str, commit: str, quiet: bool | None, date: str | None = None
) -> Record:
    """The record of one ``panoptes bench`` JSON line (``panoptes.lab.bench.common.Figure.record()``) that
    this process just measured."""
    m = fig.get("machine", {})
    name = f"bench {fig['bench']}: {fig['figure']}" + (f" ({fig['variant']})" if fig.get("variant") else "")
    tgt = fig.get("target") or {}
    target = None
    if "max" in tgt or "min" in tgt:
        target = (f"<= {tgt['max']:g}" if "max" in tgt else f">= {tgt['min']:g}") + (
            f" ({tgt['what']})" if tgt.get("what") else ""
        )
    ratios = {k: v for k, v in (fig.get("ratio") or {}).items() if isinstance(v, int | float)}
    ratio_key = next(iter(ratios), None)
    return Record(
        figure=name,
        value=float(fig["median"]),
        unit=fig["unit"],
        command=command,
        date=date or dt.date.today().isoformat(),
        commit=commit,
        machine=machine(threads=fig.get("threads")),  # this machine: --record runs where the bench ran
        load_avg=f"{m['load_avg_1min']:.2f}" if m.get("load_avg_1min") is not None else UNKNOWN,
        quiet=quiet,
        target=target,
        met=tgt.get("met") if target else None,
        ratio=ratios[ratio_key] if ratio_key else None,
        baseline_label=ratio_key,
        note=f"median of {fig.get('repeats')} (q1 {fig.get('q1')}, q3 {fig.get('q3')}); busy processes: {m.get('contend', 0)}",
        extra={"config": fig.get("config", {}), "ratios": fig.get("ratio") or {}},
    )  # fmt: skip


def from_run(figures: Sequence[dict[str, Any]], *, command: str, commit: str, quiet: bool | None) -> list[Record]:
    """The records of one run's figures. A figure with a ratio gets its baseline from the run's figure
    of the same name and unit (another variant) whose value gives that ratio, within 1 %."""
    out = []
    for fig in figures:
        rec = from_bench(fig, command=command, commit=commit, quiet=quiet)
        if rec.ratio:
            for other in figures:
                if other is fig or (other["bench"], other["figure"], other["unit"]) != (
                    fig["bench"],
                    fig["figure"],
                    fig["unit"],
                ):
                    continue
                b = float(other["median"])
                if b and any(abs(r / rec.ratio - 1) < 0.01 for r in (b / rec.value, rec.value / b) if rec.value):
                    rec = replace(
                        rec, baseline=b, baseline_label=f"{other.get('variant') or 'baseline'}; {rec.baseline_label}"
                    )
                    break
        out.append(rec)
    return out


# ---- files ---------------------------------------------------------------------------------------------------


def quiet_now() -> bool:
    """Whether other processes leave this machine's CPUs alone now (``QUIET_OTHERS_CORES``)."""
    return others_cores() < QUIET_OTHERS_CORES


def append_run(path: str | os.PathLike, figures: Sequence[dict[str, Any]], *, command: str, quiet: bool | None) -> int:
    """Append the records of one bench run's figures (its JSON lines) to ``path``. -> how many."""
    return append(path, from_run(figures, command=command, commit=git_commit(), quiet=quiet))


def append(path: str | os.PathLike, records: Iterable[Record]) -> int:
    """Append ``records`` to the JSON-lines file ``path`` (created with its folder); returns how many."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with path.open("a", encoding="utf-8") as f:
        for r in records:
            f.write(r.to_json() + "\n")
            n += 1
    return n


def read(path: str | os.PathLike) -> list[Record]:
    """The records of one JSON-lines file; a bad line raises ``DataError`` naming the file and line."""
    out = []
    path = Path(path)
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(Record.from_dict(json.loads(line)))
        except (ValueError, TypeError, KeyError) as e:
            raise DataError(f"{path}:{i} is not a result record ({e}); fix or remove that line") from e
    return out


def read_all(folder: str | os.PathLike = RESULTS_DIR) -> list[Record]:
    """Every record of every ``*.jsonl`` directly in ``folder``, file by file in name order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"no results folder {folder}; run from the repository root or pass --results")
    return [r for p in sorted(folder.glob("*.jsonl")) for r in read(p)]


# ---- the page --------------------------------------------------------------------------------------------------


def _num(v: float | None) -> str:
    if v is None:
        return ""
    return f"{v:,.4g}" if abs(v) >= 1e4 else f"{v:.4g}"


def _cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _yes_no(v: bool | None) -> str:
    return {True: "yes", False: "no", None: UNKNOWN}[v]


def render(records: Sequence[Record]) -> str:
    """``docs/results.md``: one section per machine (by label), same-run ratios first, then the other
    figures; within each, newest first, then by figure."""
    lines = [
        "# Results",
        "",
        "Generated by `panoptes bench report` (`make results`) from the records in `docs/results/*.jsonl`:",
        "do not edit by hand. A record is appended by `panoptes bench ... --record`; the records marked",
        "*seeded* were transcribed from the text that first reported them, with the date and commit of that",
        'text and the machine as it was described ("unknown" where it was not). "Quiet" means nothing else',
        "ran on the machine. Figures from different machines are not comparable; ratios measured in the same",
        "run are the ones to compare across machines.",
    ]
    by_machine: dict[str, list[Record]] = {}
    for r in records:
        by_machine.setdefault(r.machine.label, []).append(r)
    for label in sorted(by_machine):
        group = sorted(by_machine[label], key=lambda r: r.figure)
        group.sort(key=lambda r: r.date, reverse=True)  # newest first, by figure within a date
        ratios = [r for r in group if r.ratio is not None]
        others = [r for r in group if r.ratio is None]
        lines += ["", f"## {label}", ""]
        if ratios:
            lines += ["### Same-run ratios", "",
                      "| figure | value | baseline (same run) | ratio | target | met | threads | date | commit | load | quiet | command |",
                      "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
            for r in ratios:
                base = f"{_num(r.baseline)} {r.unit} " if r.baseline is not None else ""
                base += f"({r.baseline_label})" if r.baseline_label else ""
                lines.append(_row(r, [base.strip(), f"{_num(r.ratio)}x"]))
            lines.append("")
        if others:
            lines += ["### Figures", "",
                      "| figure | value | target | met | threads | date | commit | load | quiet | command |",
                      "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
            lines += [_row(r, []) for r in others]
            lines.append("")
        notes = [r for r in group if r.note]
        if notes:
            lines += ["Notes:", ""] + [f"- {_cell(r.figure)} ({r.date}): {_cell(r.note)}" for r in notes] + [""]
        while lines and lines[-1] == "":
            lines.pop()
    return "\n".join(lines) + "\n"


def _row(r: Record, middle: list[str]) -> str:
    name = _cell(r.figure) + (" *(seeded)*" if r.source == "seeded" else "")
    cells = [name, f"{_num(r.value)} {r.unit}", *map(_cell, middle), _cell(r.target or ""),
             "" if r.met is None else _yes_no(r.met), str(r.machine.threads or UNKNOWN), r.date, r.commit,
             r.load_avg, _yes_no(r.quiet), f"`{_cell(r.command)}`"]  # fmt: skip
    return "| " + " | ".join(cells) + " |"


def write_page(folder: str | os.PathLike = RESULTS_DIR, page: str | os.PathLike = RESULTS_PAGE) -> Path:
    page = Path(page)
    page.write_text(render(read_all(folder)), encoding="utf-8")
    return page
