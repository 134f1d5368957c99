"""Checkpoints are read with torch.load(weights_only=True) (issue 32): a file that would run code
when unpickled is refused with one message, and training's own checkpoints load that way."""
import ast
import glob
import math
import os

import numpy as np
import pytest
import torch

from scan_to_cad.addon.errors import ScanToCADError
from training import train

TRAINING = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Payload:
    """Unpickling this would call os.system: what weights_only=False allowed from any file."""
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_checkpoint_with_code_refused(tmp_path):
    path = str(tmp_path / "evil.pt")
    torch.save({"config": {}, "model": {}, "x": Payload()}, path)
    with pytest.raises(ScanToCADError, match="holds more than weights and plain values"):
        train.load_checkpoint(path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ScanToCADError, match="junk.pt"):
        train.load_checkpoint(str(tmp_path / "junk.pt"))


def test_saved_state_with_numpy_values_loads_weights_only(tmp_path):
    """Metrics and history hold numpy scalars and arrays: saved as plain values, they load back."""
    path = str(tmp_path / "last.pt")
    state = {"model": {"w": torch.ones(2)}, "epoch": np.int64(3), "best_score": math.inf,
             "history": [{"val_acc": np.float32(0.5), "conf": np.eye(2)}], "config": {"which": "furniture"}}
    train.save_checkpoint(path, state)
    back = train.load_checkpoint(path)
    assert back["epoch"] == 3 and type(back["epoch"]) is int
    assert back["history"][0] == {"val_acc": 0.5, "conf": [[1.0, 0.0], [0.0, 1.0]]}
    assert torch.equal(back["model"]["w"], torch.ones(2))


def test_every_torch_load_in_training_is_weights_only():
    calls = []
    for path in glob.glob(os.path.join(TRAINING, "*.py")):
        tree = ast.parse(open(path, encoding="utf-8").read())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "load" \
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch":
                kw = {k.arg: k.value for k in node.keywords}
                safe = isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True
                calls.append((os.path.basename(path), node.lineno, safe))
    assert calls and all(safe for *_, safe in calls), calls
