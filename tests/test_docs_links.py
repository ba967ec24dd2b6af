"""Every relative link in the README, docs/ and the shipped models' cards points at a file that exists,
and a link to a heading of a Markdown page (``page.md#anchor``, or ``#anchor`` within the page) at a
heading that page has (the images-only history moved to docs/ in session 48 and the object-goal
history in session 49; a moved section must not leave dead links)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)")
HEADING = re.compile(r"^#{1,6} +(.+?) *$", re.M)
FENCE = re.compile(r"^```.*?^```", re.M | re.S)


def anchors(page: Path) -> set[str]:
    """GitHub's anchors of a page's headings: lower case, punctuation dropped (not ``-`` or ``_``),
    spaces as ``-``; a repeated one gets ``-1``, ``-2``, …"""
    seen: dict[str, int] = {}
    out = set()
    for text in HEADING.findall(FENCE.sub("", page.read_text())):
        slug = re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_anchor_rule_matches_github_on_a_known_heading(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# A `memory` for K_β, sessions 27–30: 3,000 runs!\n## Same\n## Same\n```\n# not a heading\n```\n")
    assert anchors(page) == {"a-memory-for-k_β-sessions-2730-3000-runs", "same", "same-1"}


def test_relative_links_resolve():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "models").glob("*/README.md"))]
    assert len(pages) > 5
    dead, checked = [], 0
    for page in pages:
        for target, anchor in LINK.findall(page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            path = page.parent / target if target else page
            if not path.exists():
                dead.append(f"{page.relative_to(ROOT)} -> {target}")
            elif anchor and path.suffix == ".md":
                checked += 1
                if anchor not in anchors(path):
                    dead.append(f"{page.relative_to(ROOT)} -> {target}#{anchor}")
    assert not dead, dead
    assert checked > 20  # the README's index of the images-only history, at least
