"""The documentation's pages as the tests that check it read them: README.md and the manual in docs/."""

import re

from conftest import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def all_text() -> str:
    """Every page's text, one after the other."""
    return "\n".join(page.read_text() for page in PAGES)


def section(heading: str) -> str:
    """The text under ``heading`` (a whole line, e.g. '### Bad input') up to the next heading of the same
    or a higher level, in the one page that has it."""
    level = len(heading) - len(heading.lstrip("#"))
    found = [
        page.read_text() for page in PAGES if re.search(f"^{re.escape(heading)}$", page.read_text(), re.M)
    ]
    assert len(found) == 1, (heading, len(found))
    rest = re.split(f"^{re.escape(heading)}$", found[0], maxsplit=1, flags=re.M)[1]
    return re.split(f"^#{{1,{level}}} ", rest, maxsplit=1, flags=re.M)[0]
