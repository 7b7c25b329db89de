"""Every relative link in every Markdown file of the repository resolves: the file (or folder) exists,
and a ``#fragment`` into a Markdown file names one of its headings (GitHub's anchors). Links inside code
(fenced blocks, inline backticks) are not links; ``http(s):``, ``mailto:`` and bare ``#`` links are not
relative. Nothing in the docs may point outside the repository."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")
CODE = re.compile(r"`[^`]*`")


def markdown_files() -> list[Path]:
    """The repository's Markdown files: tracked or new, not ignored (no virtualenvs, data or outputs)."""
    out = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "--cached", "--others", "--exclude-standard", "*.md"],
        capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    return sorted(ROOT / p for p in out if (ROOT / p).is_file())


def links(text: str) -> list[tuple[int, str]]:
    found, fenced = [], False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            found += [(n, m.group(1)) for m in LINK.finditer(CODE.sub("", line))]
    return found


def anchors(text: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens, repeats numbered."""
    seen: dict[str, int] = {}
    out = set()
    fenced = False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        m = re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if fenced or not m:
            continue
        slug = re.sub(r"[^\w\- ]", "", m.group(2).strip().lower().replace("`", "")).replace(" ", "-")
        k = seen.get(slug, 0)
        seen[slug] = k + 1
        out.add(slug if k == 0 else f"{slug}-{k}")
    return out


def test_the_link_finder_finds_links_and_skips_code():
    text = 'see [a](docs/a.md) and ![p](x.png)\n`[not](a.md)`\n```\n[nor](b.md)\n```\n[w](https://x.org "t")'
    assert links(text) == [(1, "docs/a.md"), (1, "x.png"), (6, "https://x.org")]
    assert anchors("# Errors, stopping and continuing\n## 1.6 Camera poses\n## A\n## A") == {
        "errors-stopping-and-continuing", "16-camera-poses", "a", "a-1"}  # fmt: skip


def test_every_relative_link_in_every_markdown_file_resolves():
    files = markdown_files()
    assert ROOT / "README.md" in files and len(files) > 5
    broken = []
    for md in files:
        text = md.read_text(encoding="utf-8")
        for n, target in links(text):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
                if target.startswith("#") and target[1:] not in anchors(text):
                    broken.append(f"{md.relative_to(ROOT)}:{n}: {target} (no such heading here)")
                continue
            path, _, fragment = target.partition("#")
            dest = (md.parent / path).resolve()
            where = f"{md.relative_to(ROOT)}:{n}: {target}"
            if not dest.is_relative_to(ROOT):
                broken.append(f"{where} (points outside the repository)")
            elif not dest.exists():
                broken.append(f"{where} (no such file)")
            elif fragment and dest.suffix == ".md" and fragment not in anchors(dest.read_text(encoding="utf-8")):
                broken.append(f"{where} (no heading #{fragment} in {dest.relative_to(ROOT)})")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_nothing_in_the_repository_points_at_the_shared_notes():
    offenders = [
        f"{p.relative_to(ROOT)}"
        for p in markdown_files()
        if "../shared" in p.read_text(encoding="utf-8") or "shared/docs" in p.read_text(encoding="utf-8")
    ]
    assert not offenders, offenders
