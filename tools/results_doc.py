"""The writer of docs/results.md for the benchmarks: training/results_doc.py (shared with
training.evaluate, which must not import tools/)."""
from scan_to_cad.training.results_doc import (HEADER, RESULTS, ROOT, machine_info, read_section,  # noqa: F401
                                              speed_note, speed_probe, update_section)
