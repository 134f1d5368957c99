"""The index of a batch: one row per scan, written as OUT_DIR/index.json, index.csv and the
contact sheet index.html, all three replaced together (addon.outputs) after every finished scan,
so an interrupted batch leaves an index that matches the files beside it."""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import html
import io
import json
import os

from ..addon.outputs import OutputSet

FORMAT = "scan_to_cad.batch/1"
NOT_RUN = "not run: the batch stopped before this scan"
CSV_COLUMNS = ("name", "status", "message", "objects", "classes", "unidentified", "seconds_total",
               "seconds_import", "seconds_reconstruct", "seconds_write", "seconds_render", "seconds_cpu", "attempts",
               "peak_memory_mb", "size_bytes", "sha256", "settings_hash", "input")
SECONDS = ("total", "import", "reconstruct", "write", "render", "cpu")  # a row's seconds, csv's seconds_<k>
OUTPUT_KINDS = {"blend": ".blend", "glb": ".glb", "report": ".json", "preview": ".png"}


def settings_hash(settings, options: dict) -> str:
    """16 hex digits naming the settings and the options that change a scan's outputs."""
    text = json.dumps({"settings": dataclasses.asdict(settings), "options": options}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def output_paths(out_dir: str, name: str, options: dict) -> dict[str, str]:
    """{kind: absolute path} of the outputs a scan's job writes (blend and report always)."""
    wanted = ["blend", "report", *(["glb"] if options.get("glb") else []),
              *(["preview"] if options.get("render") else [])]
    return {k: os.path.join(out_dir, name, f"{name}{OUTPUT_KINDS[k]}") for k in wanted}


def pending_row(scan, shash: str) -> dict:
    """The row of a scan not (yet) run: status skipped."""
    return {"name": scan.name, "input": scan.path, "size_bytes": scan.size, "sha256": scan.sha256,
            "settings_hash": shash, "status": "skipped", "message": NOT_RUN, "objects": 0, "classes": {},
            "unidentified": 0, "seconds": {}, "attempts": 0, "outputs": {}, "warnings": []}


def load_index(out_dir: str) -> dict[str, dict]:
    """The rows of OUT_DIR/index.json by name ({} when there is none or it cannot be read)."""
    try:
        with open(os.path.join(out_dir, "index.json"), encoding="utf-8") as fh:
            doc = json.load(fh)
        return {r["name"]: r for r in doc["scans"]} if doc.get("format") == FORMAT else {}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def resumable(old: dict | None, scan, shash: str, out_dir: str) -> bool:
    """--resume keeps a scan whose earlier row is done, for the same input bytes (wherever the file
    is now) and settings, with every output it lists still in place."""
    return bool(old and old.get("status") == "done" and old.get("sha256") == scan.sha256 and scan.sha256
                and old.get("settings_hash") == shash
                and all(os.path.isfile(os.path.join(out_dir, rel)) for rel in old.get("outputs", {}).values()))


def counts(rows: list[dict]) -> dict[str, int]:
    return {s: sum(r["status"] == s for r in rows) for s in ("done", "failed", "skipped")}


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        sec = r.get("seconds", {})
        flat = {**r, "classes": " ".join(f"{k}={v}" for k, v in sorted(r["classes"].items())),
                **{f"seconds_{k}": sec.get(k, "") for k in SECONDS}}
        w.writerow([flat.get(c, "") for c in CSV_COLUMNS])
    return buf.getvalue()


def html_text(rows: list[dict], title: str) -> str:
    """The contact sheet: one card per scan, its preview (with --render), status and objects."""
    cards = []
    for r in rows:
        e = html.escape
        preview = r["outputs"].get("preview")
        img = (f'<a href="{e(preview)}"><img src="{e(preview)}" alt="{e(r["name"])}"></a>' if preview
               else '<div class="none">no preview</div>')
        classes = ", ".join(f"{k} &times;{v}" for k, v in sorted(r["classes"].items())) or "no objects"
        what = (f"{classes}; {r['unidentified']} unidentified" if r["status"] == "done" else e(r["message"]))
        secs = r.get("seconds", {}).get("total")
        links = " ".join(f'<a href="{e(p)}">{k}</a>' for k, p in r["outputs"].items())
        cards.append(f'<div class="card {r["status"]}">{img}<b>{e(r["name"])}</b> {r["status"]}'
                     f'{f" ({secs:.1f} s)" if secs else ""}<br>{what}<br>{links}</div>')
    c = counts(rows)
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>" + html.escape(title) + "</title>"
            "<style>body{font-family:sans-serif}.card{display:inline-block;vertical-align:top;width:260px;"
            "margin:6px;padding:6px;border:2px solid #ccc;font-size:13px}.card img{width:256px}"
            ".failed{border-color:#d33}.skipped{border-color:#aaa;color:#777}.done{border-color:#3a3}"
            ".none{width:256px;height:60px;background:#eee}</style></head><body>\n"
            f"<h1>{html.escape(title)}</h1><p>{c['done']} done, {c['failed']} failed, {c['skipped']} skipped "
            "(index.json, index.csv)</p>\n" + "\n".join(cards) + "\n</body></html>\n")


def write_index(out_dir: str, rows: list[dict], header: dict) -> list[str]:
    """Replace index.json, index.csv and index.html together (never half-written)."""
    doc = {"format": FORMAT, **header, "counts": counts(rows), "scans": rows}
    with OutputSet() as out:
        for name, text in (("index.json", json.dumps(doc, indent=1, allow_nan=False)),
                           ("index.csv", csv_text(rows)),
                           ("index.html", html_text(rows, f"Scan to CAD batch: {out_dir}"))):
            final = out.add(os.path.join(out_dir, name), os.path.splitext(name)[1], name)
            out.write_text(final, text)
        return out.commit()
