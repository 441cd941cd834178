"""The manual builds as a site (`mkdocs build --strict`: every page in the nav, no broken link between
pages or anchor) and every link of README.md and docs/*.md resolves: files relative to the page, and
#anchors as mkdocs slugs the target page's headings."""

import re
import subprocess
import sys
from pathlib import Path

import markdown  # Python-Markdown, which mkdocs (a test extra) renders with

from conftest import ROOT
from doc_pages import PAGES

LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)\)")


def prose(text: str) -> str:
    """The text without fenced code blocks and inline code (where brackets are not links)."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "", text)


def anchors(page: Path) -> set[str]:
    """The ids mkdocs gives the headings of ``page`` (Python-Markdown's toc slugs, duplicates numbered)."""
    md = markdown.Markdown(extensions=["toc", "tables", "fenced_code"])
    md.convert(page.read_text())
    ids, stack = set(), list(md.toc_tokens)
    while stack:
        token = stack.pop()
        ids.add(token["id"])
        stack.extend(token["children"])
    return ids


def links(page: Path) -> list[str]:
    return [target for target in LINK.findall(prose(page.read_text())) if not re.match(r"[a-z]+:", target)]


def test_the_manual_builds_strictly(tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--config-file",
            str(ROOT / "mkdocs.yml"),
            "--site-dir",
            str(tmp_path / "site"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    nav = re.findall(r"^  - [^:]+: (\S+\.md)$", (ROOT / "mkdocs.yml").read_text(), re.M)
    assert sorted(nav) == sorted(p.name for p in PAGES if p.parent == ROOT / "docs")
    for name in nav:
        assert (tmp_path / "site" / ("" if name == "index.md" else name[:-3]) / "index.html").is_file(), name


def test_every_link_of_the_readme_and_the_manual_resolves():
    checked, broken = 0, []
    for page in PAGES:
        for target in links(page):
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}: no such file")
            elif anchor and (file.suffix != ".md" or anchor not in anchors(file)):
                broken.append(f"{page.relative_to(ROOT)}: {target}: no heading with this anchor")
            checked += 1
    assert not broken, broken
    assert checked > 40


def test_the_readme_is_short_and_keeps_the_two_set_up_commands():
    readme = (ROOT / "README.md").read_text()
    assert len(readme) <= 10_000
    assert "make demo" in readme and "make test" in readme
    image = re.search(r"!\[[^\]]*\]\(([^)]+\.png)\)", readme)
    assert (
        image and image.group(1).startswith("reports/paper/") and (ROOT / image.group(1)).is_file()
    )  # committed output
