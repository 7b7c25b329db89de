"""Each row's best and worst episode video in the ledger: which episode is picked, where its video comes
from, that it is kept under the size limit, and the results page that shows them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from panoptes.report import row_videos
from panoptes.report.ledger import Ledger, LedgerError, write_ledger_report
from panoptes.viz.video import VideoWriter
from test_ledger import PROTOCOL, record

SCENARIOS = ["nominal", "camera-dropout"]


def two_scenarios(variant, seed, nominal, dropout):
    r = record(variant, seed, nominal)
    r["evaluations"]["camera-dropout"] = {
        "episodes": [{"seed": 100_000 + k, "score": s} for k, s in enumerate(dropout)]
    }
    return r


def test_best_and_worst_are_the_first_of_equal_scores_in_ledger_order():
    records = [two_scenarios("neck", 1, [0.2, 0.9], [0.9, 0.1]), two_scenarios("neck", 0, [0.5, 0.1], [0.9, 0.3]),
               record("do-nothing", None, [0.0, 0.0, 0.0])]  # fmt: skip
    picks = row_videos.row_extremes(records, SCENARIOS)
    best, worst = picks["neck"]["best"], picks["neck"]["worst"]
    # seed 0 comes before seed 1, nominal before camera-dropout, then the episode
    assert (best.cell, best.scenario, best.episode_seed) == ("neck/seed0", "camera-dropout", 100_000)
    assert (worst.cell, worst.scenario, worst.episode_seed) == ("neck/seed0", "nominal", 100_001)
    assert list(picks["do-nothing"]) == ["best"]  # every episode scores the same: one video


def _video(path, frames=20, size=(64, 48), seed=0):
    rng = np.random.default_rng(seed)
    with VideoWriter(path, 10.0) as v:
        for _ in range(frames):
            v.write(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))  # noise: hard to compress
    return path


def test_shrink_keeps_every_frame_under_the_limit(tmp_path):
    src = _video(tmp_path / "big.mp4", frames=30, size=(160, 96))
    limit = src.stat().st_size // 3
    how = row_videos.shrink(src, tmp_path / "small.mp4", max_bytes=limit)
    assert (tmp_path / "small.mp4").stat().st_size == how["bytes"] < limit
    assert how["frames"] == 30 and (how["crf"] > 28 or how["scale"] < 1)
    import av

    with av.open(str(tmp_path / "small.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 30
    with pytest.raises(ValueError, match="no encoding under 10 bytes"):
        row_videos.shrink(src, tmp_path / "tiny.mp4", max_bytes=10)


def _evaluation(eval_root, rec, scenario, videos):
    """A cell's evaluation folder as ``sim.evaluate`` leaves it: result.json and the kept videos."""
    folder = row_videos.eval_folder(eval_root, rec, scenario)
    folder.mkdir(parents=True)
    eps = []
    for k, e in enumerate(rec["evaluations"][scenario]["episodes"]):
        video = _video(folder / f"episode{k:03d}_seed{e['seed']}.mp4", seed=k) if k in videos else None
        eps.append({"seed": e["seed"], "score": e["score"], "video": None if video is None else str(video)})
    (folder / "result.json").write_text(json.dumps({"episodes": eps}))
    return folder


def test_update_copies_the_cells_videos_and_says_what_is_missing(tmp_path):
    book = Ledger(root=tmp_path / "ledger")
    book.check_protocol(PROTOCOL)
    a, b = record("whole_body", 0, [0.5, 1.0, 0.0]), record("top_down", 0, [0.2, 0.4])
    book.write(a)
    book.write(b)
    eval_root = tmp_path / "out" / "eval"
    _evaluation(eval_root, a, "nominal", videos={1, 2})
    folder = _evaluation(eval_root, b, "nominal", videos={0, 1})
    bad = json.loads((folder / "result.json").read_text())
    bad["episodes"][0]["score"] = 0.3  # another evaluation than the record's
    (folder / "result.json").write_text(json.dumps(bad))

    changed = row_videos.update(book, eval_root, log=lambda *_: None)
    videos = book.root / "videos"
    assert sorted(p.name for p in changed) == ["index.json", "whole_body-best.mp4", "whole_body-worst.mp4"]
    index = json.loads((videos / "index.json").read_text())["rows"]
    assert index["whole_body"]["best"]["episode_seed"] == 100_001 and index["whole_body"]["best"]["bytes"] < 1e6
    assert index["whole_body"]["worst"]["score"] == 0.0
    assert "another evaluation than the record's" in index["top_down"]["best"]["missing"]
    assert row_videos.update(book, eval_root, log=lambda *_: None) == []  # up to date: nothing changes

    # a new cell that beats the row's best replaces that video, and only that one
    c = record("whole_body", 1, [1.0, 0.2, 0.3])
    book.write(c)
    changed = row_videos.update(book, eval_root, log=lambda *_: None)  # its evaluation is not on this machine
    index = json.loads((videos / "index.json").read_text())["rows"]
    assert index["whole_body"]["best"]["cell"] == "whole_body/seed0"  # 1.0 at seed 0 comes first: unchanged
    assert [p.name for p in changed] == []


def test_a_reference_row_filmed_again_must_give_its_recorded_score(tmp_path):
    proto = {**PROTOCOL, "sim_task": "sweep-easy", "size": 32, "episode_seconds": 1.0}
    book = Ledger(root=tmp_path / "ledger")
    book.check_protocol(proto)
    rec = dict(record("do-nothing", None, [0.0]), protocol=proto)
    book.write(rec)
    changed = row_videos.update(book, tmp_path / "nothing-here", log=lambda *_: None)
    index = json.loads((book.root / "videos" / "index.json").read_text())["rows"]
    assert index["do-nothing"]["best"]["source"] == "filmed again from its seed"
    assert (book.root / "videos" / "do-nothing-best.mp4") in changed

    wrong = dict(record("expert", None, [0.123]), protocol=proto)  # not what the expert scores
    book.write(wrong)
    with pytest.raises(LedgerError, match="filmed again it scored .*, the record says 0.1230"):
        row_videos.update(book, tmp_path / "nothing-here", log=lambda *_: None)


def test_the_results_page_gives_verdicts_only_with_seeds_on_both_sides(tmp_path):
    book = Ledger(root=tmp_path / "sweep-matrix")
    book.check_protocol(PROTOCOL)
    for seed, shift in enumerate((0.0, 0.05, -0.05)):
        book.write(record("whole_body", seed, list(np.clip(np.linspace(0.5, 0.9, 10) + shift, 0, 1))))
        book.write(record("top_down", seed, list(np.clip(np.linspace(0.1, 0.5, 10) + shift / 2, 0, 1))))
    book.write(record("neck", 0, list(np.linspace(0.4, 0.8, 10))))
    written = write_ledger_report(book.root)
    md = written["markdown"]
    assert md == tmp_path / "sweep-matrix.md" and written["html"] == tmp_path / "sweep-matrix.html"
    text = md.read_text()
    assert "| whole_body > top_down | nominal | +40.0 [+29.6, +50.4] | 3 vs 3 | 10 | holds |" in text
    assert "| whole_body > neck | nominal |" in text
    assert "not judged: a side with one training run has no seed spread" in text
    assert "Rebuild it with `panoptes report --ledger" in text and "`aaaaaaaa` (7 cells)" in text
    html = written["html"].read_text()
    assert "whole_body &gt; top_down" in html and 'src="sweep-matrix.png"' in html
    first = {k: p.read_bytes() for k, p in written.items() if k != "sweep"}
    again = write_ledger_report(book.root)
    assert {k: p.read_bytes() for k, p in again.items() if k != "sweep"} == first  # the same ledger, the same page
