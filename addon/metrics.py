"""Metrics shared by training, the benchmarks and the tests (the paper, Sect. 5.1)."""
from __future__ import annotations

import numpy as np


def relative_floor(ranges) -> np.ndarray:
    """The denominator floor of the relative error Er, per parameter: 10% of the larger
    |bound|, so a parameter whose true value may be 0 (an offset, an angle from 0) keeps
    a finite error. `ranges`: anything with `.lows` and `.highs` (a registry
    TemplateClass, training's Layout)."""
    return 0.1 * np.maximum(np.abs(ranges.lows), np.abs(ranges.highs))


def relative_error(estimate, truth, ranges) -> np.ndarray:
    """Er = |estimate - truth| / max(|truth|, relative_floor(ranges)), elementwise."""
    estimate, truth = np.asarray(estimate), np.asarray(truth)
    return np.abs(estimate - truth) / np.maximum(np.abs(truth), relative_floor(ranges))
