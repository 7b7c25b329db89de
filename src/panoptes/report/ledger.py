"""The results ledger of an ablation matrix: one small JSON record per finished cell, kept in the
repository (``docs/results/<task>-matrix/cells/``), so a matrix carries across machines.

A cell is finished on every machine once its record exists: the matrix driver skips it (``--rerun``
overrides). The bulky intermediates (demonstrations, feature caches, checkpoints, the MLflow file)
stay on the machine that made them and are rebuilt from seeds elsewhere; what a record holds is
enough to rebuild the whole table with no MLflow store and no checkpoint
(``panoptes report --ledger DIR``):

- the cell: variant, training seed (none for a reference row);
- the protocol it was run under (``protocol``): one matrix, one protocol, and a record made under
  another is refused by name;
- training: steps, minutes, the checkpoint's sha256 and its held-out action error;
- the machine: CPU model, AMX or not, cores, threads, feature and inference precision, torch version;
- the git commit and the exact command;
- the demonstrations: task, seeds, count, and a hash of their recorded joints and actions (and, apart,
  of their images);
- per scenario, every evaluation episode's seed and score.

Beside the cells, ``stages.jsonl`` holds one line per one-off stage a machine paid before its cells
(collecting the demonstrations, building a feature cache): what it made, its minutes, the machine and
the commit. Every machine that starts the matrix afresh pays them again; the report shows each.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from panoptes.errors import DataError

SCHEMA = "panoptes.matrix-cell/1"
CELLS = "cells"  # not a key: the records' folder inside the ledger
PROTOCOL = "protocol.json"  # not a key: the ledger's protocol file
STAGES = "stages.jsonl"  # not a key: the one-off stages' records, one JSON object per line
STAGE_SCHEMA = "panoptes.matrix-stage/1"
REQUIRED_STAGE = ("schema", "stage", "minutes", "machine", "git", "command", "date")
REQUIRED = ("schema", "cell", "variant", "seed", "protocol", "training", "machine", "git", "command",
            "demonstrations", "evaluations", "date")  # fmt: skip
REQUIRED_MACHINE = ("cpu", "amx_bf16", "cores", "threads", "feature_precision", "eval_precision", "torch")
TRAINING_KEYS = ("compute_rule", "profile", "overrides")  # bind once a trained cell is recorded
REQUIRED_TRAINING = ("steps", "minutes", "checkpoint_sha256", "held_out_action_error")


class LedgerError(DataError):
    """A ledger record that cannot be used: says which file and what is wrong with it."""


def record_name(cell: str) -> str:
    """``whole_body/seed0`` -> ``whole_body-seed0.json``; a reference row keeps its name."""
    return cell.replace("/", "-") + ".json"


@dataclass(frozen=True, kw_only=True)
class Ledger:
    root: Path

    @property
    def cells_dir(self) -> Path:
        return self.root / CELLS

    def path(self, cell: str) -> Path:
        return self.cells_dir / record_name(cell)

    def protocol(self) -> dict[str, Any] | None:
        p = self.root / PROTOCOL
        return _read_json(p) if p.exists() else None

    def check_protocol(self, protocol: dict[str, Any]) -> str | None:
        """Adopt ``protocol`` for an empty ledger; refuse a different one, naming the settings that differ.

        The training settings (``TRAINING_KEYS``: the budget rule, the profile, the extra overrides)
        bind only once a trained cell is recorded: the reference rows train nothing, so they may be
        recorded before the budget pilot has chosen the budget. -> a line saying what was updated."""
        have = self.protocol()
        if have is None:
            self.root.mkdir(parents=True, exist_ok=True)
            write_json(self.root / PROTOCOL, protocol)
            return None
        differ = {k for k in set(have) | set(protocol) if have.get(k) != protocol.get(k)}
        trained = any(r["seed"] is not None for r in self.records())
        if differ and not trained and differ <= set(TRAINING_KEYS):
            write_json(self.root / PROTOCOL, protocol)
            return f"{self.root / PROTOCOL}: no trained cell yet, so the training settings are now the run's ({', '.join(sorted(differ))})"
        if differ:
            shown = "; ".join(f"{k}: ledger {have.get(k)!r}, now {protocol.get(k)!r}" for k in sorted(differ))
            raise LedgerError(
                f"{self.root / PROTOCOL}: this matrix was started under another protocol ({shown}); "
                "run with the ledger's settings, or give a new ledger folder with --ledger"
            )
        return None

    def records(self) -> list[dict[str, Any]]:
        """Every record, checked; a broken one is refused by name."""
        if not self.cells_dir.is_dir():
            return []
        return [read_record(p) for p in sorted(self.cells_dir.glob("*.json"))]

    def finished(self, cell: str) -> dict[str, Any] | None:
        p = self.path(cell)
        return read_record(p) if p.exists() else None

    @property
    def stages_path(self) -> Path:
        return self.root / STAGES

    def stages(self) -> list[dict[str, Any]]:
        """Every stage record, in the order they were added; a broken line is refused by file and line."""
        path = self.stages_path
        if not path.exists():
            return []
        out = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as e:
                raise LedgerError(f"{path}:{n}: not valid JSON ({e.msg}); remove or repair that line") from None
            missing = [k for k in REQUIRED_STAGE if not isinstance(record, dict) or k not in record]
            if missing:
                raise LedgerError(f"{path}:{n}: the stage record has no {', '.join(missing)}")
            out.append(record)
        return out

    def add_stage(self, record: dict[str, Any]) -> Path:
        """Append one stage record (the file is rewritten whole, atomically: a crash keeps the old one)."""
        from panoptes.data.writer import atomic_write_text

        missing = [k for k in REQUIRED_STAGE if k not in record]
        if missing:
            raise ValueError(f"a stage record needs {', '.join(missing)}")
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.stages_path
        have = path.read_text() if path.exists() else ""
        if have and not have.endswith("\n"):
            have += "\n"
        atomic_write_text(path, have + json.dumps(record) + "\n")
        return path

    def write(self, record: dict[str, Any]) -> Path:
        check_record(record, self.path(record["cell"]))
        self.cells_dir.mkdir(parents=True, exist_ok=True)
        path = self.path(record["cell"])
        write_json(path, record)
        return path


def read_record(path: Path) -> dict[str, Any]:
    record = _read_json(path)
    check_record(record, path)
    return record


def check_record(record: Any, path: Path) -> None:
    """Refuse a record that lacks a field or whose episodes are malformed, naming the file."""
    if not isinstance(record, dict):
        raise LedgerError(f"{path}: a ledger record must be a JSON object, got {type(record).__name__}")
    missing = [k for k in REQUIRED if k not in record]
    if missing:
        raise LedgerError(
            f"{path}: the record has no {', '.join(missing)}; rerun the cell (--rerun {record.get('cell', '?')})"
        )
    if record["schema"] != SCHEMA:
        raise LedgerError(f"{path}: schema {record['schema']!r}, this panoptes reads {SCHEMA!r}")
    for key, needed in (("machine", REQUIRED_MACHINE), ("training", REQUIRED_TRAINING)):
        part = record[key]
        if key == "training" and part is None and record["seed"] is None:
            continue  # a reference row trains nothing
        lacking = [k for k in needed if not isinstance(part, dict) or k not in part]
        if lacking:
            raise LedgerError(f"{path}: the record's {key} has no {', '.join(lacking)}")
    evals = record["evaluations"]
    if not isinstance(evals, dict) or not evals:
        raise LedgerError(f"{path}: the record's evaluations must map each scenario to its episodes")
    for scenario, ev in evals.items():
        eps = ev.get("episodes") if isinstance(ev, dict) else None
        if (
            not isinstance(eps, list)
            or not eps
            or not all(isinstance(e, dict) and {"seed", "score"} <= set(e) for e in eps)
        ):
            raise LedgerError(f"{path}: evaluations.{scenario}.episodes must be a list of {{seed, score}}")


def machine(*, threads: int, feature_precision: str, eval_precision: str) -> dict[str, Any]:
    """The machine a cell ran on, as the ledger records it."""
    import torch

    from panoptes.cpu import has_amx_bf16

    return {"cpu": cpu_model(), "amx_bf16": has_amx_bf16(), "cores": os.cpu_count(), "threads": int(threads),
            "feature_precision": feature_precision, "eval_precision": eval_precision, "torch": torch.__version__,
            "python": platform.python_version()}  # fmt: skip


def cpu_model() -> str:
    from panoptes.cpu import cpu_model as model

    return model() or platform.processor() or platform.machine()


def git_state(where: Path) -> dict[str, Any]:
    """The commit the code ran at and whether its tracked files had changes (``dirty``)."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(where), *args], capture_output=True, text=True, check=True
        ).stdout.strip()

    try:
        return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.CalledProcessError):
        return {"commit": "unknown", "dirty": None}


_CODE_STATE: dict[str, dict[str, Any]] = {}


def code_state(where: Path) -> dict[str, Any]:
    """``git_state`` of the code this process runs: taken the first time it is asked for and kept.

    The matrix driver asks as it starts. It commits each record as the cell lands, which moves HEAD;
    HEAD at the time of a later record names the previous record's commit, not the code that was
    imported. The first answer does."""
    key = str(Path(where).resolve())
    if key not in _CODE_STATE:
        _CODE_STATE[key] = git_state(Path(where))
    return dict(_CODE_STATE[key])


def command_line() -> str:
    """The command as typed: ``python -m panoptes.lab.ablations ...`` (``-m`` puts the file in argv[0])."""
    if not sys.argv:
        return "?"
    first = Path(sys.argv[0])
    here = Path(__file__).resolve().parents[1]  # the panoptes package
    if first.suffix == ".py" and first.resolve().is_relative_to(here):
        module = ".".join(("panoptes", *first.resolve().relative_to(here).with_suffix("").parts))
        return " ".join(["python", "-m", module, *sys.argv[1:]])
    return " ".join(["python", *sys.argv])


def now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def commit_record(path: Path, message: str, *more: Path) -> str:
    """``git commit --only`` of one record and ``more`` files that go with it (other staged changes stay
    staged; a file in ``more`` that no longer exists is committed as removed). -> what git said."""
    where = path.parent
    top = subprocess.run(["git", "-C", str(where), "rev-parse", "--show-toplevel"], capture_output=True, text=True)
    if top.returncode:
        return f"not committed: {path} is not in a git repository"
    rels = [os.path.relpath(p, top.stdout.strip()) for p in (path, *more)]
    for cmd in (["add", "-A", "--", *rels], ["commit", "-q", "--only", "-m", message, "--", *rels]):
        r = subprocess.run(["git", "-C", top.stdout.strip(), *cmd], capture_output=True, text=True)
        if r.returncode:
            return f"not committed ({' '.join(cmd[:1])}: {(r.stderr or r.stdout).strip()})"
    return "committed"


def _read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except OSError as e:
        raise LedgerError(f"{path}: cannot read it ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise LedgerError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None


def write_json(path: Path, payload: Any) -> None:
    from panoptes.data.writer import atomic_write_text

    atomic_write_text(path, json.dumps(payload, indent=1) + "\n")


# ---- the table from the ledger alone ---------------------------------------------------------------


def episodes_from_records(records: list[dict[str, Any]]):
    """Ledger records -> the report's ``RunEpisodes`` (one per cell and scenario), as MLflow would give."""
    from panoptes.report.results import EvalRun, RunEpisodes

    out = []
    for r in records:
        task = r["protocol"].get("sim_task") or r["protocol"].get("task", "?")
        training = r["training"] or {}
        for scenario, ev in r["evaluations"].items():
            eps = ev["episodes"]
            scores = [float(e["score"]) for e in eps]
            run = EvalRun(run_id=f"ledger:{r['cell']}:{scenario}", task=task, scenario=scenario, variant=r["variant"],
                          score=sum(scores) / len(scores), seed=str(eps[0]["seed"]),
                          train_seed=None if r["seed"] is None else str(r["seed"]))  # fmt: skip
            out.append(RunEpisodes(run=run, experiment_id="ledger", seeds=[int(e["seed"]) for e in eps], scores=scores,
                                   train_steps=training.get("steps"), train_minutes=training.get("minutes")))  # fmt: skip
    return out


def provenance_table(records: list[dict[str, Any]]) -> str:
    """Where and how every cell was made: the machine, the precision, the commit, the demonstrations."""
    lines = ["| cell | date | CPU | AMX | threads | features / eval | torch | commit | steps | minutes | "
             "held-out error (rad) | demonstrations |", "|---|" + "---|" * 11]  # fmt: skip
    for r in sorted(records, key=lambda r: (r["seed"] is not None, r["variant"], r["seed"] or 0)):
        m, t, d = r["machine"], r["training"] or {}, r["demonstrations"] or {}
        err, minutes = t.get("held_out_action_error"), t.get("minutes")
        lines.append(
            f"| {r['cell']} | {r['date'][:10]} | {m['cpu']} | {'yes' if m['amx_bf16'] else 'no'} | {m['threads']} | "
            f"{m['feature_precision']} / {m['eval_precision']} | {m['torch']} | {r['git']['commit'][:8]}"
            f"{' (dirty)' if r['git'].get('dirty') else ''} | {t.get('steps', '–')} | "
            f"{'–' if minutes is None else f'{minutes:.1f}'} | {'–' if err is None else f'{err:.4f}'} | "
            + (f"{d.get('count')} × {d.get('task')}, {str(d.get('trajectory_sha256'))[:12]} |" if d else "– |")
        )
    return "\n".join(lines)


def _minutes(record: dict[str, Any]) -> float:
    """A cell's training and evaluation minutes together (a reference row trains for none)."""
    trained = (record["training"] or {}).get("minutes") or 0.0
    return trained + sum(e.get("minutes") or 0.0 for e in record["evaluations"].values())


def cost_table(records: list[dict[str, Any]], stages: list[dict[str, Any]]) -> str:
    """What the matrix cost, from the records' own minutes: per row and CPU, training and evaluation
    summed over its cells, the seconds per evaluation episode, and the totals with the one-off stages."""
    rows: dict[tuple[str, str], dict[str, float]] = {}
    passes: dict[Any, float] = {}  # training seed (None: the reference rows) -> minutes
    for r in records:
        c = rows.setdefault((r["variant"], r["machine"]["cpu"]), {"cells": 0, "train": 0.0, "eval": 0.0, "episodes": 0})
        c["cells"] += 1
        c["train"] += (r["training"] or {}).get("minutes") or 0.0
        for ev in r["evaluations"].values():
            c["eval"] += ev.get("minutes") or 0.0
            c["episodes"] += len(ev["episodes"])
        passes[r["seed"]] = passes.get(r["seed"], 0.0) + _minutes(r)
    lines = ["| row | CPU | cells | training (min) | evaluation (min) | s per episode | total (min) |",
             "|---|" + "---|" * 6]  # fmt: skip
    for (variant, cpu), c in sorted(rows.items()):
        per = 60 * c["eval"] / c["episodes"] if c["episodes"] else 0.0
        lines.append(f"| {variant} | {cpu} | {c['cells']} | {c['train']:.1f} | {c['eval']:.1f} | {per:.1f} | "
                     f"{c['train'] + c['eval']:.1f} |")  # fmt: skip
    cells = sum(passes.values())
    staged = sum(r["minutes"] for r in stages)
    by_seed = ", ".join(f"seed {k}: {v:.0f} min" for k, v in sorted((k, v) for k, v in passes.items() if k is not None))
    lines += ["", f"Cells: {cells:.0f} min ({cells / 60:.1f} h) over {len(records)} records"
              + (f"; one pass of every trained row, by training seed: {by_seed}" if by_seed else "")
              + (f"; the reference rows: {passes[None]:.0f} min" if None in passes else "") + ". One-off stages in the "
              f"ledger: {staged:.0f} min over {len(stages)} record{'' if len(stages) == 1 else 's'} (a stage made before stage records existed "
              f"is not among them). Minutes are wall time on the machine that ran the cell, busy or not."]  # fmt: skip
    return "\n".join(lines)


def stage_record(stage: str, minutes: float, **what: Any) -> dict[str, Any]:
    """A one-off stage's record for ``Ledger.add_stage``: ``what`` says what it made (counts, sizes)."""
    import torch

    return {"schema": STAGE_SCHEMA, "stage": stage, "minutes": round(float(minutes), 2), **what,
            "machine": machine(threads=torch.get_num_threads(), feature_precision="fp32", eval_precision="fp32"),
            "git": code_state(Path(__file__).parent), "command": command_line(), "date": now()}  # fmt: skip


def stages_table(stages: list[dict[str, Any]]) -> str:
    """What each machine paid before its cells: one row per stage record."""
    known = set(REQUIRED_STAGE) | {"python"}
    lines = ["| date | stage | what | minutes | CPU | AMX | threads | commit |", "|---|" + "---|" * 7]
    for r in stages:
        m = r["machine"]
        what = ", ".join(f"{k} {v}" for k, v in r.items() if k not in known)
        lines.append(
            f"| {r['date'][:16].replace('T', ' ')} | {r['stage']} | {what} | {r['minutes']:.1f} | {m.get('cpu')} | "
            f"{'yes' if m.get('amx_bf16') else 'no'} | {m.get('threads')} | {r['git']['commit'][:8]} |"
        )
    return "\n".join(lines)


PAPER_CLAIM = "whole_body"  # the paper's sweep: whole-body "outperforming all baselines"
NOT_RUN = "not-run.json"  # not a key: {variant: why its row was not run}, written by whoever decided it


def comparisons(episodes) -> list[dict[str, Any]]:
    """The paper's comparisons, one per learned row and scenario: whole_body − X on the shared episode
    seeds with its 95 % interval, and what it says. A verdict needs at least 2 training runs a side
    (else the training-seed spread is not measured): *holds* when the interval is above 0, *reversed*
    when below, *not resolved* when it holds 0."""
    from panoptes.report.render import REFERENCE_FIRST, REFERENCE_LAST, SCENARIO_ORDER, _order, _runs
    from panoptes.report.stats import Method, paired_difference

    rows = _order([e.run.variant for e in episodes], REFERENCE_FIRST, REFERENCE_LAST)
    scenarios = _order([e.run.scenario for e in episodes], known=SCENARIO_ORDER)
    out = []
    for v in rows:
        if v in (PAPER_CLAIM, *REFERENCE_FIRST, *REFERENCE_LAST):
            continue
        for s in scenarios:
            mine = [e for e in episodes if e.run.variant == v and e.run.scenario == s]
            base = [e for e in episodes if e.run.variant == PAPER_CLAIM and e.run.scenario == s]
            d = paired_difference(_runs(base)[0], _runs(mine)[0]) if mine and base else None
            if d is None:
                continue
            if min(len(mine), len(base)) < 2 or d.method in (Method.EPISODES, Method.NONE):
                verdict = "not judged: a side with one training run has no seed spread"
            elif d.low > 0:
                verdict = "holds"
            elif d.high < 0:
                verdict = "reversed"
            else:
                verdict = "not resolved (the interval holds 0)"
            out.append({"variant": v, "scenario": s, "difference": d, "runs": (len(base), len(mine)),
                        "verdict": verdict})  # fmt: skip
    return out


def comparisons_table(rows: list[dict[str, Any]]) -> str:
    lines = [f"| comparison | scenario | {PAPER_CLAIM} − variant (pp) | runs | seeds | verdict |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for c in rows:
        d = c["difference"]
        lines.append(f"| {PAPER_CLAIM} > {c['variant']} | {c['scenario']} | {100 * d.mean:+.1f} "
                     f"[{100 * d.low:+.1f}, {100 * d.high:+.1f}] | {c['runs'][0]} vs {c['runs'][1]} | "
                     f"{d.n_episodes} | {c['verdict']} |")  # fmt: skip
    return "\n".join(lines)


def commits_summary(records: list[dict[str, Any]]) -> str:
    """``abcdef12 (4 cells), 12345678 (2 cells, one dirty)``: the commits the cells ran at."""
    counts: dict[str, list[bool]] = {}
    for r in sorted(records, key=lambda r: r["date"]):
        counts.setdefault(r["git"]["commit"][:8], []).append(bool(r["git"].get("dirty")))
    return ", ".join(f"`{c}` ({len(d)} cell{'s' * (len(d) != 1)}" + (f", {sum(d)} with uncommitted edits" if any(d)
                     else "") + ")" for c, d in counts.items())  # fmt: skip


def not_run(book: Ledger) -> dict[str, str]:
    path = book.root / NOT_RUN
    if not path.exists():
        return {}
    data = _read_json(path)
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise LedgerError(f"{path}: must map each row that was not run to the reason, as text")
    return data


def write_ledger_report(root: str | Path, out_dir: str | Path | None = None, *, html: bool = True) -> dict[str, Path]:
    """``panoptes report --ledger ROOT``: the matrix's results from its records alone, as
    ``OUT/<ledger name>.md`` with its bar chart (PNG) and an HTML page showing each row's best and
    worst episode (``panoptes.report.row_videos``). ``out_dir`` defaults to the ledger's parent folder,
    so ``docs/results/sweep-matrix`` gives ``docs/results/sweep-matrix.md``. Nothing in it depends on
    the day it is built: the same ledger always gives the same files."""
    from panoptes.report.render import bar_chart, markdown

    book = Ledger(root=Path(root))
    records = book.records()
    if not records:
        raise LedgerError(f"{book.cells_dir}: no cell records; run the matrix first (make ablations)")
    episodes = episodes_from_records(records)
    out = Path(out_dir) if out_dir is not None else book.root.parent
    out.mkdir(parents=True, exist_ok=True)
    name = book.root.resolve().name
    written: dict[str, Path] = {}
    dates = sorted(r["date"][:10] for r in records)
    rel = os.path.relpath(book.root, out)
    here = os.path.relpath(book.root)  # as run from the checkout's root, however the path was given
    cmd = f"panoptes report --ledger {book.root if here.startswith('..') else here}" + (
        "" if out_dir is None else f" --out {out}"
    )
    learned = [r for r in records if r["seed"] is not None]
    text = [
        f"# Ablation matrix: {', '.join(sorted({e.run.task for e in episodes}))}",
        "",
        f"Built from the results ledger [`{rel}/`]({rel}/) alone ({len(records)} cell records: {len(learned)} "
        f"trained cells and {len(records) - len(learned)} reference rows), made between {dates[0]} and "
        f"{dates[-1]}. Cells ran at commits {commits_summary(records)}. Rebuild it with `{cmd}`.",
        "",
    ]
    proto = book.protocol()
    if proto:
        text += ["Protocol: " + ", ".join(f"{k} = {v}" for k, v in proto.items()), ""]
    pilot = book.root / "pilot.json"
    if pilot.exists():
        text += [f"The training budget was chosen once, on {PAPER_CLAIM} alone, by the budget pilot "
                 f"([`pilot.json`]({rel}/pilot.json)), and every row trains for it.", ""]  # fmt: skip
    if skipped := not_run(book):
        text += ["Rows not run: " + "; ".join(f"**{v}**: {why}" for v, why in sorted(skipped.items())), ""]
    text.append(markdown(episodes))
    tasks = sorted({e.run.task for e in episodes})
    for task in tasks:
        png = out / (f"{name}.png" if len(tasks) == 1 else f"{name}-{task}.png")
        written[task] = bar_chart([e.run for e in episodes], png, task, episodes)
        text.append(f"![{task}]({png.name})\n")
    if rows := comparisons(episodes):
        text += ["## The paper's comparisons", "",
                 f"The paper finds {PAPER_CLAIM} above every baseline on the sweep. Each row below is {PAPER_CLAIM} "
                 "minus the variant on the evaluation seeds both have, with the report's 95 % interval over the "
                 "training seeds and the scenes.", "", comparisons_table(rows), ""]  # fmt: skip
    from panoptes.report import row_videos

    index = row_videos.read_index(book).get("rows", {})
    if index:
        text += ["## Best and worst episode of each row", "", "| row | episode | cell | scenario | episode seed | "
                 "score | video |", "|---|---|---|---|---|---|---|"]  # fmt: skip
        for variant, entries in index.items():
            for label, e in entries.items():
                shown = (
                    f"[{e['file']}]({rel}/{row_videos.VIDEOS}/{e['file']})"
                    if "missing" not in e
                    else f"missing: {e['missing']}"
                )
                both = " (and worst: every episode scores the same)" if e.get("both") else ""
                text.append(f"| {variant} | {label}{both} | {e['cell']} | {e['scenario']} | {e['episode_seed']} | "
                            f"{e['score']:.3f} | {shown} |")  # fmt: skip
        text.append("")
    text += ["## Provenance of every cell", "", provenance_table(records), ""]
    stages = book.stages()
    text += ["## What the cells cost", "", cost_table(records, stages), ""]
    if stages:
        text += ["## One-off stages, per machine", "",
                 "What each machine paid before its cells (collection, feature caches): a fresh machine pays them "
                 "again, a machine that kept its data folder does not.", "", stages_table(stages), ""]  # fmt: skip
    md = out / f"{name}.md"
    md.write_text("\n".join(text))
    written = {"markdown": md, **written}
    if html:
        from panoptes.report.html import write_ledger_html

        charts = {t: p for t, p in written.items() if t in tasks}
        written["html"] = write_ledger_html(book, out / f"{name}.html", episodes, charts, index, rows, PAPER_CLAIM)
    return written
