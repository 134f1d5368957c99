"""The writer of docs/results.md for the benchmarks: training/results_doc.py (shared with
training.evaluate, which must not import tools/)."""
from scan_to_cad.training.results_doc import (DETAIL, HEADER, RESULTS, ROOT, detail_link,  # noqa: F401
                                              detail_path, machine_info, read_section, speed_note,
                                              speed_probe, update_section, update_with_detail)
