"""Each row's best and worst evaluation episode as a small video, kept in a results ledger.

A ledger record holds every evaluation episode's seed and score, not its video: the evaluations keep
only their best and worst episode's video (``video_episodes="extremes"``), in the run folder of the
machine that made them, and those go when the machine goes. So the videos a report shows travel the
way the records do: ``<ledger>/videos/`` holds, for each row (variant), the video of its best and of
its worst episode over all its cells and scenarios, re-encoded to under 1 MB, and
``<ledger>/videos/index.json`` says which episode each one is. The matrix driver updates them with
each cell it records and commits them with the record.

Which episode: the best is the highest score, the worst the lowest; on a tie the first in ledger order
(training seed, then scenario in the protocol's order, then episode). That is the order in which an
evaluation keeps its videos (the first of equal scores), so the pick is always an episode whose video
its cell kept. A row whose every episode scores the same has one video, its best and its worst.

Where the video comes from, in this order:
- the cell's own evaluation folder on this machine (``<out>/eval/<seed>/<task>_<scenario>_<variant>``),
  used only when that folder's ``result.json`` holds exactly the record's episode seeds and scores;
- a reference row (expert, do-nothing) is filmed again from its episode seed: its policy needs no
  checkpoint, and the new episode must reproduce the recorded score, or nothing is kept;
- otherwise the entry says what is missing and how to make it (run the cell again on a machine).
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

VIDEOS = "videos"  # inside the ledger
INDEX = "index.json"
MAX_BYTES = 1_000_000  # each committed video stays under this
SCORE_TOLERANCE = 1e-9  # a re-filmed reference episode must give the recorded score
REFERENCE_ROWS = ("expert", "do-nothing")
LABELS = ("best", "worst")


@dataclass(frozen=True)
class Pick:
    """One evaluation episode of a row, as its record holds it."""

    variant: str
    cell: str
    training_seed: int | None
    scenario: str
    episode: int  # its index in the cell's evaluation
    episode_seed: int
    score: float


def _scenario_rank(scenario: str, order: list[str]) -> tuple[int, str]:
    return (order.index(scenario), scenario) if scenario in order else (len(order), scenario)


def ledger_order(records: list[dict[str, Any]], scenarios: list[str]) -> list[Pick]:
    """Every evaluation episode of the ledger, in ledger order (row, training seed, scenario, episode)."""
    out = []
    for r in sorted(records, key=lambda r: (r["variant"], -1 if r["seed"] is None else r["seed"])):
        for scenario in sorted(r["evaluations"], key=lambda s: _scenario_rank(s, scenarios)):
            for k, ep in enumerate(r["evaluations"][scenario]["episodes"]):
                out.append(Pick(variant=r["variant"], cell=r["cell"], training_seed=r["seed"], scenario=scenario,
                                episode=k, episode_seed=int(ep["seed"]), score=float(ep["score"])))  # fmt: skip
    return out


def row_extremes(records: list[dict[str, Any]], scenarios: list[str]) -> dict[str, dict[str, Pick]]:
    """Per row: {"best": Pick, "worst": Pick}; a single {"best"} when every episode scores the same."""
    rows: dict[str, list[Pick]] = {}
    for p in ledger_order(records, scenarios):
        rows.setdefault(p.variant, []).append(p)
    out = {}
    for variant, eps in rows.items():
        best = max(eps, key=lambda p: p.score)  # max and min return the first of equal keys
        worst = min(eps, key=lambda p: p.score)
        out[variant] = {"best": best} if best.score == worst.score else {"best": best, "worst": worst}
    return out


# ---- where a video comes from ------------------------------------------------------------------------


def eval_folder(eval_root: Path, record: dict[str, Any], scenario: str) -> Path:
    """The folder the matrix driver evaluates a cell's scenario into (``sim.evaluate.result_dir``)."""
    from panoptes.sim.evaluate import _slug

    sub = "reference" if record["seed"] is None else f"seed{record['seed']}"
    task = record["protocol"].get("sim_task") or record["protocol"]["task"]
    return Path(eval_root) / sub / f"{task}_{scenario}_{_slug(record['variant'])}"


def local_video(eval_root: Path, record: dict[str, Any], pick: Pick) -> tuple[Path | None, str]:
    """The cell's own video of ``pick`` on this machine. -> (path or None, why not)."""
    folder = eval_folder(eval_root, record, pick.scenario)
    try:
        result = json.loads((folder / "result.json").read_text())
    except FileNotFoundError:
        return None, f"no evaluation of {pick.cell} ({pick.scenario}) on this machine ({folder})"
    except (OSError, json.JSONDecodeError) as e:
        return None, f"{folder / 'result.json'} is unreadable ({e})"
    want = [(int(e["seed"]), float(e["score"])) for e in record["evaluations"][pick.scenario]["episodes"]]
    have = [(int(e["seed"]), float(e["score"])) for e in result.get("episodes", [])]
    if have != want:
        return None, f"{folder / 'result.json'} is another evaluation than the record's (its seeds or scores differ)"
    video = result["episodes"][pick.episode].get("video")
    if not video or not Path(video).exists():
        return None, f"the evaluation in {folder} kept no video of episode {pick.episode}"
    return Path(video), ""


def film_reference(record: dict[str, Any], pick: Pick, work: Path) -> Path:
    """Film a reference row's episode again from its seed; it must give the recorded score."""
    from panoptes.report.ledger import LedgerError
    from panoptes.sim.evaluate import EvalConfig, evaluate

    proto = record["protocol"]
    size = int(proto.get("size", 96))
    overrides = {} if proto.get("episode_seconds") is None else {"episode_seconds": proto["episode_seconds"]}
    cfg = EvalConfig(task=proto.get("sim_task") or proto["task"], scenario=pick.scenario, episodes=1,
                     seed=pick.episode_seed, width=size, height=size, task_overrides=overrides, out_dir=str(work),
                     sheets=False, videos=True, video_episodes="all", progress=False, mlflow_uri=None,
                     variant=pick.variant, precision=record["machine"].get("eval_precision", "fp32"))  # fmt: skip
    result = evaluate(pick.variant, cfg)
    ep = result["episodes"][0]
    if abs(float(ep["score"]) - pick.score) > SCORE_TOLERANCE:
        raise LedgerError(f"{pick.cell}, {pick.scenario}, episode seed {pick.episode_seed}: filmed again it scored "
                          f"{ep['score']:.4f}, the record says {pick.score:.4f}; not the recorded episode, so no video "
                          "is kept (is the simulator the one the record was made with?)")  # fmt: skip
    return Path(ep["video"])


# ---- a video small enough to commit ------------------------------------------------------------------


def shrink(src: Path, dst: Path, max_bytes: int = MAX_BYTES) -> dict[str, Any]:
    """Re-encode ``src`` (H.264, a slower preset, a higher CRF, then a smaller frame) until it is under
    ``max_bytes``; written atomically. -> how: {"bytes", "crf", "scale", "frames"}."""
    from panoptes.viz.video import VideoWriter, import_av

    av = import_av()
    with av.open(str(src)) as container:
        stream = container.streams.video[0]
        fps = float(stream.average_rate or 10)
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    if not frames:
        raise ValueError(f"{src}: no video frames")
    import cv2

    dst.parent.mkdir(parents=True, exist_ok=True)
    for scale in (1.0, 0.75, 0.5):
        h, w = frames[0].shape[:2]
        size = (2 * round(w * scale / 2), 2 * round(h * scale / 2))
        scaled = frames if scale == 1.0 else [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames]
        for crf in (28, 32, 36, 40):
            tmp = dst.with_name(f".{dst.name}.part.mp4")
            with VideoWriter(tmp, fps, crf=crf, preset="slow") as out:
                for f in scaled:
                    out.write(f)
            if (n := tmp.stat().st_size) < max_bytes:
                tmp.replace(dst)
                return {"bytes": n, "crf": crf, "scale": scale, "frames": len(frames)}
            tmp.unlink()
    raise ValueError(f"{src}: no encoding under {max_bytes} bytes, even at half size and CRF 40")


# ---- the ledger's videos -----------------------------------------------------------------------------


def read_index(book) -> dict[str, Any]:
    path = Path(book.root) / VIDEOS / INDEX
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {"rows": {}}
    except (OSError, json.JSONDecodeError) as e:
        from panoptes.report.ledger import LedgerError

        raise LedgerError(f"{path}: unreadable ({e}); delete it and run `panoptes report --ledger {book.root} "
                          "--videos-from OUT` to make it again") from None  # fmt: skip


def update(book, eval_root: str | Path | None, *, film: bool = True, log=print) -> list[Path]:
    """Bring ``<ledger>/videos/`` up to date with the ledger's records. -> the files it changed or
    removed (for the caller's commit)."""
    from panoptes.data.writer import atomic_write_text

    records = book.records()
    proto = book.protocol() or {}
    scenarios = list(proto.get("scenarios") or [])
    by_cell = {r["cell"]: r for r in records}
    folder = Path(book.root) / VIDEOS
    index = read_index(book)
    old_rows = index.get("rows", {})
    rows: dict[str, Any] = {}
    changed: list[Path] = []
    for variant, picks in sorted(row_extremes(records, scenarios).items()):
        entries = {}
        for label, pick in picks.items():
            name = f"{variant}-{label}.mp4"
            want = {**asdict(pick), "label": label, "file": name, "both": len(picks) == 1}
            have = old_rows.get(variant, {}).get(label, {})
            if {k: have.get(k) for k in want} == want and "bytes" in have and (folder / name).exists():
                entries[label] = have  # the committed video is this episode already
                continue
            src, why = local_video(Path(eval_root), by_cell[pick.cell], pick) if eval_root else (None, "no run folder")
            source = "the cell's evaluation"
            with tempfile.TemporaryDirectory() as tmp:
                if src is None and film and variant in REFERENCE_ROWS:
                    log(f"videos: filming {pick.cell} {pick.scenario} episode seed {pick.episode_seed} again")
                    src, source = film_reference(by_cell[pick.cell], pick, Path(tmp)), "filmed again from its seed"
                if src is None:
                    entries[label] = {**want, "missing": why}
                    log(f"videos: {variant} {label}: missing ({why})")
                    continue
                how = shrink(src, folder / name)
            entries[label] = {**want, **how, "source": source}
            changed.append(folder / name)
            log(f"videos: {variant} {label} = {pick.cell} {pick.scenario} episode seed {pick.episode_seed} "
                f"(score {pick.score:.3f}), {how['bytes'] / 1e6:.2f} MB")  # fmt: skip
        stale = folder / f"{variant}-worst.mp4"
        if "worst" not in entries and stale.exists():  # its episodes now all score the same
            stale.unlink()
            changed.append(stale)
        rows[variant] = entries
    new = {"rows": rows, "max_bytes": MAX_BYTES}
    if new != index:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / INDEX, json.dumps(new, indent=1) + "\n")
        changed.append(folder / INDEX)
    return changed
