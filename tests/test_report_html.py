"""The report's intervals as the HTML page uses them, and the page built from a real MLflow store with
real videos."""

import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from panoptes.report.stats import Method, cell_interval, paired_difference
from panoptes.sim.evaluate import log_to_mlflow
from panoptes.viz.video import VideoWriter


def test_cell_interval_covers_the_mean_and_sees_both_levels():
    rng = np.random.default_rng(0)
    flat = cell_interval([dict.fromkeys(range(10), 0.5), dict.fromkeys(range(10), 0.5)])
    assert flat.mean == flat.low == flat.high == 0.5 and flat.n_runs == 2 and flat.n_episodes == 10
    few = cell_interval([dict(enumerate(rng.uniform(size=5)))])
    many = cell_interval([dict(enumerate(rng.uniform(size=200)))])
    assert few.low <= few.mean <= few.high and many.high - many.low < few.high - few.low
    # runs that disagree: a wide interval however many episodes each has (the seed level counts)
    apart = cell_interval([dict.fromkeys(range(100), v) for v in (0.0, 1.0, 0.0, 1.0)])
    assert apart.mean == 0.5 and apart.high - apart.low > 0.4
    with pytest.raises(ValueError, match="at least one run"):
        cell_interval([{}])


def test_paired_difference_uses_the_shared_episode_seeds():
    base = {s: 0.2 + 0.01 * s for s in range(20)}
    shifted = {s: v + 0.3 for s, v in base.items()}
    d = paired_difference([shifted], [base])
    assert d.mean == pytest.approx(0.3) and d.high - d.low < 1e-9 and d.n_episodes == 20
    assert d.method is Method.EXACT  # a constant shift: no spread to make an interval of
    assert paired_difference([{100: 1.0}], [base]) is None


def _video(path: Path, colour) -> None:
    with VideoWriter(path, fps=10) as v:
        for _ in range(5):
            v.write(np.full((48, 64, 3), colour, np.uint8))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    uri = f"sqlite:///{root}/mlflow.db"
    rows = [("whole_body", "0", "nominal", [1.0, 0.5, 0.75]), ("whole_body", "1", "nominal", [0.75, 1.0, 0.5]),
            ("whole_body", "0", "camera-dropout", [0.5, 0.25, 0.5]), ("top_down", "0", "nominal", [0.25, 0.0, 0.5]),
            ("top_down", "0", "camera-dropout", [0.0, 0.25, 0.0]), ("expert", None, "nominal", [1.0, 1.0, 1.0])]  # fmt: skip
    for i, (variant, train_seed, scenario, scores) in enumerate(rows):
        art = root / f"art{i}"
        art.mkdir()
        for k, s in enumerate(scores):
            _video(art / f"episode{k:03d}_seed{100 + k}.mp4", (int(255 * s), 80, 40))
        tags = {"panoptes.train_seed": train_seed} if train_seed is not None else {}
        result = {"task": "sweep-easy", "scenario": scenario, "variant": variant, "policy": "x", "blink_mode": "mask",
                  "score_mean": float(np.mean(scores)), "score_std": float(np.std(scores)), "success_rate": 0.0,
                  "episodes": [{"score": s} for s in scores],
                  "config": {"episodes": 3, "seed": 100, "width": 32, "height": 32, "tags": tags}}  # fmt: skip
        log_to_mlflow(result, uri, "panoptes-eval", art)
    return root, uri


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def _write(store):
    from panoptes.report.html import write_html

    root, uri = store
    return write_html(uri, "panoptes-eval", root / "page" / "report.html")


def test_html_page_structure_is_self_contained(store):
    path = _write(store)
    raw = path.read_text()
    page = _Page()
    page.feed(raw)
    tables = [a for t, a in page.tags if t == "table"]
    assert len(tables) == 1 and tables[0]["data-task"] == "sweep-easy"
    text = "".join(page.text)
    assert 0 < raw.index("<th>nominal</th>") < raw.index("<th>camera-dropout</th>")
    rows = re.findall(r"<tr><th>([^<]+)</th><td>", raw)
    assert rows == ["expert", "top_down", "whole_body"]  # reference rows first (render._order)
    # whole_body nominal pools two training seeds: 6 episodes; its interval is printed
    assert "2 run(s), 6 episodes" in text and re.search(r"\d+\.\d \[\d+\.\d, \d+\.\d\]", text)
    assert "Δ vs whole_body" in text  # top_down's paired difference on the shared episode seeds
    videos = [a for t, a in page.tags if t == "video"]
    assert len(videos) == 6  # best and worst of each of the three variants
    assert all(a["src"].startswith("data:video/mp4;base64,") for a in videos)
    charts = [a for t, a in page.tags if t == "img"]
    assert len(charts) == 1 and charts[0]["src"].startswith("data:image/png;base64,")
    links = [a["href"] for t, a in page.tags if t == "a"]
    assert links and all(h.startswith("http://127.0.0.1:5000/#/experiments/") for h in links)
    # nothing is fetched when the page opens: no src or stylesheet outside the page itself
    assert not [a for t, a in page.tags if "src" in a and not a["src"].startswith("data:")]
    assert not [a for t, a in page.tags if t == "link"]


@pytest.mark.browser
def test_html_page_in_headless_chromium(store, tmp_path):
    import cv2

    from panoptes.report.html import browser_check

    assert shutil.which("chromium"), "Debian's chromium is not installed: run `make browser-deps`"
    seen = browser_check(_write(store), tmp_path / "shot.png")
    img = cv2.imread(str(seen["screenshot"]))
    assert img.shape[:2] == (1800, 1400) and img.std() > 10  # something was drawn, not a blank page
    assert seen["videos"] == 6 and "<table" in seen["dom"] and "whole_body" in seen["dom"]
    assert seen["videos_ok"] == 6, re.findall(r'id="status">[^<]*', seen["dom"])
