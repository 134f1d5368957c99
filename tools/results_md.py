"""docs/results.md is shared by several benchmarks: each owns the text between its
markers `<!-- NAME:start -->` and `<!-- NAME:end -->` and replaces only that."""
from __future__ import annotations

import os

RESULTS_MD = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "results.md")
HEADER = "# Scan to CAD: measured results\n\nEach section is written by the command named in it.\n"


def write_section(name: str, body: str, path: str = RESULTS_MD) -> str:
    """Replace (or append) the section `name` of `path` with `body`; returns the path."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        text = HEADER
    block = f"{start}\n{body.rstrip()}\n{end}"
    i, j = text.find(start), text.find(end)
    if i >= 0 and j > i:
        text = text[:i] + block + text[j + len(end):]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)
    return path
