"""docs/results.md is shared by every benchmark and by the evaluation: each owns one
section between ``<!-- NAME:start -->`` and ``<!-- NAME:end -->`` and replaces only that.

    from scan_to_cad.training.results_doc import update_section
    update_section("bench_import", markdown_text)

A tool with long tables writes its summary there and the rest under the same name on the
detail page beside it (docs/results_detail.md), with a link between the two:

    update_with_detail("bench_batch", summary_text + "\n\n" + detail_link(heading), detail_text)

It lives in training/ because training must not import tools/ (tools import training);
tools/results_doc.py re-exports it for the benchmarks.
"""
from __future__ import annotations

import os
import platform
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "docs", "results.md")
HEADER = ("# Scan to CAD: measured results\n\n"
          "Every figure here is written by the script named in its section; rerun it to reproduce.\n")
DETAIL_NAME = "results_detail.md"
DETAIL = os.path.join(ROOT, "docs", DETAIL_NAME)
DETAIL_HEADER = ("# Results in detail\n\n"
                 "The long tables behind the summaries of [results.md](results.md), written by the same scripts "
                 "(`tools/results_doc.update_with_detail`) between the same marker comments, `NAME:start` and "
                 "`NAME:end`: do not edit between them by hand; rerun the command named in the section.\n")


def machine_info() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        mem = f", {os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.0f} GiB RAM"
    except (ValueError, OSError, AttributeError):
        mem = ""
    return f"{cpu}, {os.cpu_count()} cores{mem}, Python {platform.python_version()}"


def speed_probe(repeats: int = 5) -> float:
    """A fixed single-threaded workload (sorting the same 1M random floats), median ms of
    `repeats`: how fast this shared machine is at the moment of a measurement, so that
    runs at different times can be compared (other processes take its cores in turns)."""
    import time

    import numpy as np

    a = np.random.default_rng(0).random(1_000_000)
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        np.sort(a)
        out.append((time.perf_counter() - t) * 1e3)
    return float(np.median(out))


def speed_note() -> str:
    """The speed probe as the benches print it beside the load average."""
    return f"speed probe {speed_probe():.1f} ms (results_doc.speed_probe: lower is a faster moment)"


def _pattern(name: str) -> re.Pattern:
    return re.compile(re.escape(f"<!-- {name}:start -->") + r"(.*?)" + re.escape(f"<!-- {name}:end -->"), re.S)


def read_section(name: str, path: str = RESULTS) -> str | None:
    """The current text of section `name` (between its markers), or None."""
    try:
        with open(path, encoding="utf-8") as fh:
            m = _pattern(name).search(fh.read())
    except OSError:
        return None
    return m.group(1) if m else None


def update_section(name: str, body: str, path: str = RESULTS, header: str = HEADER) -> str:
    """Replace (or append) the section `name` of docs/results.md (or `path`, started with
    `header` where it does not exist yet) with `body`."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        text = header
    block = f"{start}\n{body.rstrip()}\n{end}"
    pat = _pattern(name)
    text = pat.sub(lambda _m: block, text) if pat.search(text) else text.rstrip() + "\n\n" + block + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)  # readers never see a half-written file
    return path


def detail_path(path: str = RESULTS) -> str:
    """The detail page beside the summary page `path` (docs/results_detail.md for docs/results.md)."""
    return os.path.join(os.path.dirname(os.path.abspath(path)), DETAIL_NAME)


def anchor(heading: str) -> str:
    """GitHub's link anchor of a markdown heading: "## A + b (c)" -> "a--b-c"."""
    return re.sub(r"[^\w\- ]", "", heading.lstrip("#").strip().lower()).replace(" ", "-")


def detail_link(heading: str) -> str:
    """A markdown link from the summary page to the detail page's section under `heading`."""
    title = heading.lstrip("#").strip()
    return f"[{title}]({DETAIL_NAME}#{anchor(title)})"


def update_with_detail(name: str, summary: str, detail: str, path: str = RESULTS) -> tuple[str, str]:
    """Section `name` of `path` becomes `summary`, section `name` of the detail page beside it
    `detail` (each replaced, never appended twice); returns both paths."""
    return update_section(name, summary, path), update_section(name, detail, detail_path(path), DETAIL_HEADER)
