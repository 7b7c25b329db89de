"""Progress lines where no terminal draws a bar: one complete line at the start, then at most every
``every_s`` seconds, and at the end, with the rate and the time left."""

import io

from panoptes.progress import Progress


def test_progress_prints_whole_lines_in_a_log():
    out = io.StringIO()
    with Progress(100, "feature cache (tiny)", "steps", every_s=3600, stream=out) as p:
        for _ in range(10):
            p.update(10)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and "\r" not in out.getvalue()  # the start and the end; nothing in between
    assert lines[0].startswith("feature cache (tiny): 0/100 steps (0 %)")
    assert lines[1].startswith("feature cache (tiny): 100/100 steps (100 %)") and lines[1].endswith("0 s left")
