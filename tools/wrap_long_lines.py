"""Wrap the docstring and comment lines that ruff reports too long (E501), once, after `ruff format`.

    python tools/wrap_long_lines.py [PATH ...]   (default: factorgraph_cal factors tests benchmarks examples)

ruff format wraps code, and black's string processing splits long string literals, but neither
rewraps prose. This does, the way a person would: a long docstring or comment line is cut at its
last space within the limit and the rest is put at the start of the next line when that line
continues the same paragraph (same indentation, not a list item, not a deeper block such as an
equation), else on a new line of the same indentation. A trailing comment too long for its line
goes on its own line above the code. Nothing else changes: string literals, `# noqa`, `# type:`
and lines without a space to cut at are left and listed. A one-off for the switch to ruff: delete
it once the tree is formatted.
"""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
import tokenize
from pathlib import Path

LIMIT = 110
RUFF = str(Path(sys.executable).with_name("ruff"))
ITEM = re.compile(r"(?:[-*•] |\d+[.)] )")
KEEP = re.compile(r"#\s*(?:noqa|type:|pragma|fmt:)")


def long_rows(paths) -> dict[str, list[int]]:
    out = subprocess.run(
        [RUFF, "check", "--select", "E501", "--output-format", "json", *paths], capture_output=True, text=True
    ).stdout
    rows: dict[str, list[int]] = {}
    for item in json.loads(out or "[]"):
        rows.setdefault(item["filename"], []).append(item["location"]["row"])
    return rows


def docstrings(text: str) -> list[tuple[int, int]]:
    """(first, last) line (1-based) of every string that is a statement of its own and triple-quoted."""
    toks = [t for t in tokenize.generate_tokens(io.StringIO(text).readline) if t.type != tokenize.COMMENT]
    out = []
    for i, t in enumerate(toks):
        if t.type != tokenize.STRING or not re.match(r"[rRuU]?('''|\"\"\")", t.string):
            continue
        before = toks[i - 1].type if i else tokenize.NEWLINE
        after = toks[i + 1].type if i + 1 < len(toks) else tokenize.NEWLINE
        if before in (
            tokenize.NEWLINE,
            tokenize.NL,
            tokenize.INDENT,
            tokenize.DEDENT,
            tokenize.ENCODING,
        ) and after in (tokenize.NEWLINE, tokenize.ENDMARKER):
            out.append((t.start[0], t.end[0]))
    return out


def comments(text: str) -> dict[int, int]:
    """Line (1-based) → column of its comment."""
    return {
        t.start[0]: t.start[1]
        for t in tokenize.generate_tokens(io.StringIO(text).readline)
        if t.type == tokenize.COMMENT
    }


def cut(line: str, start: int) -> int | None:
    """The index of the last space at which ``line`` can be cut to fit, not before ``start``."""
    p = line.rfind(" ", start, LIMIT + 1)
    return p if p > start else None


def balanced(line: str, start: int, p: int) -> int:
    """A cut for a line of its own: the space nearest the middle of the text, if the tail is short."""
    if len(line) - p > LIMIT // 3:
        return p
    middle = (start + len(line)) // 2
    spaces = [i for i in range(start + 1, p + 1) if line[i] == " "]
    return min(spaces, key=lambda i: abs(i - middle)) if spaces else p


def indent(line: str) -> str:
    return line[: len(line) - len(line.lstrip())]


def wrap_doc(lines: list[str], k: int, first: int, last: int) -> bool:
    """Wrap docstring line k (0-based) of a docstring on lines first..last (0-based)."""
    line = lines[k]
    ind = indent(line)
    if k != first and len(ind) >= len(indent(lines[first])) + 4:  # a block: an equation, a command
        return False
    item = ITEM.match(line[len(ind) :].lstrip("\"'"))
    start = len(ind) + (3 if k == first else 0) + (len(item.group()) if item else 0) + 8
    p = cut(line, start)
    if p is None:
        return False
    head, tail = line[:p].rstrip(), line[p + 1 :].lstrip()
    cont = ind + ("  " if item else "")
    nxt = lines[k + 1] if k < last else None
    if (
        nxt is not None
        and nxt.strip()
        and indent(nxt) == cont
        and not ITEM.match(nxt.strip())
        and not nxt.strip().startswith(('"""', "'''"))
    ):
        lines[k : k + 2] = [head, cont + tail + " " + nxt.strip()]
    else:
        p = balanced(line, start, p)
        lines[k : k + 1] = [line[:p].rstrip(), cont + line[p + 1 :].lstrip()]
    return True


def wrap_comment(lines: list[str], k: int, col: int, comment_cols: dict[int, int]) -> bool:
    line = lines[k]
    code, text = line[:col], line[col:]
    if KEEP.match(text):
        return False
    if code.strip():  # a trailing comment: on its own line above the code
        lines[k : k + 1] = [indent(line) + text, code.rstrip()]
        return True
    prefix = code + ("# " if text.startswith("# ") else "#")
    p = cut(line, len(prefix) + 8)
    if p is None:
        return False
    head, tail = line[:p].rstrip(), line[p + 1 :].lstrip()
    nxt = lines[k + 1] if k + 1 < len(lines) else ""
    if (
        comment_cols.get(k + 2) == col
        and not nxt[:col].strip()
        and nxt[col:].startswith(prefix[col:])
        and nxt[len(prefix) :].strip()
        and not ITEM.match(nxt[len(prefix) :])
    ):
        lines[k : k + 2] = [head, prefix + tail + " " + nxt[len(prefix) :].strip()]
    else:
        p = balanced(line, len(prefix) + 8, p)
        lines[k : k + 1] = [line[:p].rstrip(), prefix + line[p + 1 :].lstrip()]
    return True


def fix(path: Path) -> None:
    """Wrap what can be wrapped in ``path``."""
    tried: set[str] = set()
    while True:
        text = path.read_text()
        lines = text.split("\n")
        docs = docstrings(text)
        cols = comments(text)
        for k, line in enumerate(lines):
            if len(line) <= LIMIT or line in tried:
                continue
            tried.add(line)
            doc = next(((a - 1, b - 1) for a, b in docs if a - 1 <= k <= b - 1), None)
            if doc is not None:
                done = wrap_doc(lines, k, *doc)
            elif k + 1 in cols:
                done = wrap_comment(lines, k, cols[k + 1], cols)
            else:
                done = False
            if done:
                path.write_text("\n".join(lines))
                break
        else:
            return


def main(argv: list[str]) -> int:
    paths = argv or [
        p for p in ("factorgraph_cal", "factors", "tests", "benchmarks", "examples") if Path(p).exists()
    ]
    for name in sorted(long_rows(paths)):
        fix(Path(name))
    left = long_rows(paths)
    for name in sorted(left):
        print("\n".join(f"{name}:{row}" for row in sorted(left[name])))
    print(
        f"{sum(map(len, left.values()))} lines left over {LIMIT} characters (string literals, noqa comments, "
        "blocks, unbreakable text)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
