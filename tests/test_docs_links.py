"""Every relative link in the README, docs/ and the shipped models' cards points at a file that exists
(the images-only history moved to docs/ in session 48; a moved file must not leave dead links)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_relative_links_resolve():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "models").glob("*/README.md"))]
    assert len(pages) > 5
    dead = [f"{page.relative_to(ROOT)} -> {target}" for page in pages for target in LINK.findall(page.read_text())
            if "://" not in target and not (page.parent / target).exists()]
    assert not dead, dead
