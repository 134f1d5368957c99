"""Start a training run from a shipped model: the weights of an exported .onnx loaded into the torch model.

The shipped models' checkpoints are not kept, only their .onnx files (onnx/). torch's export
folds each 3D convolution's batch norm into the convolution (a weight and a bias) and stores
the transformer's linear weights transposed under generated names. This module maps every
initializer back onto the model's state_dict and rebuilds the folded batch norms so that the
model computes what the .onnx computes, in eval mode exactly and in train mode nearly: each
norm gets the running mean and variance of its convolution's output over calibration clouds,
and the scale and shift that undo them (weight = sqrt(var + eps), bias = mean + folded bias).
`load_onnx_weights` checks the result against onnxruntime and refuses a mismatch.

    python -m training.train --init-onnx onnx/furniture.onnx ...   (fine-tuning; training.train)
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

#: Largest |torch - onnxruntime| of the logits and parameters accepted after loading.
TOLERANCE = 2e-4


def _initializers(onnx_path: str) -> dict[str, np.ndarray]:
    import onnx
    from onnx import numpy_helper
    model = onnx.load(onnx_path)
    return {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}


def _folded_pairs(model: nn.Module) -> list[tuple[str, nn.Conv3d, nn.BatchNorm3d]]:
    """(conv name, conv, its norm) for every Conv3d without bias followed by a BatchNorm3d, in order."""
    pairs = []
    for name, mod in model.named_modules():
        if isinstance(mod, nn.Sequential):
            kids = list(mod.named_children())
            for (n1, a), (_, b) in zip(kids, kids[1:]):
                if isinstance(a, nn.Conv3d) and a.bias is None and isinstance(b, nn.BatchNorm3d):
                    pairs.append((f"{name}.{n1}", a, b))
    return pairs


def _unnamed_linears(model: nn.Module, named: set[str]) -> list[tuple[str, nn.Linear]]:
    """Linear layers whose weight the export stored under a generated name (in module order)."""
    return [(n, m) for n, m in model.named_modules()
            if isinstance(m, nn.Linear) and f"{n}.weight" not in named]


@torch.no_grad()
def load_onnx_weights(model: nn.Module, onnx_path: str, calibration: tuple[np.ndarray, np.ndarray]) -> float:
    """Load onnx_path's weights into model (an SMANet built from the same config) in place.
    calibration: (voxels, size) inputs as training.data.make_inputs gives, a few hundred clouds,
    for the folded norms' statistics. Returns the largest |torch - onnxruntime| over them;
    raises ValueError when the graph does not map onto the model or the outputs disagree."""
    import onnxruntime as ort

    inits = _initializers(onnx_path)
    state = model.state_dict()
    named = {k for k in inits if k in state}
    for k in named:
        if tuple(inits[k].shape) != tuple(state[k].shape):
            raise ValueError(f"{onnx_path}: {k} has shape {inits[k].shape}, the model {tuple(state[k].shape)}")
        state[k].copy_(torch.from_numpy(inits[k].copy()))
    conv_keys = [k for k in inits if k.startswith("onnx::Conv_")]
    mat_keys = [k for k in inits if k.startswith("onnx::MatMul_")]
    order = lambda k: int(k.rsplit("_", 1)[1])  # noqa: E731  (the export numbers them in graph order)
    conv_keys.sort(key=order)
    mat_keys.sort(key=order)
    pairs = _folded_pairs(model)
    if len(conv_keys) != 2 * len(pairs):
        raise ValueError(f"{onnx_path}: {len(conv_keys)} folded convolution tensors for {len(pairs)} conv + norm pairs")
    linears = _unnamed_linears(model, named)
    if len(mat_keys) != len(linears):
        raise ValueError(f"{onnx_path}: {len(mat_keys)} generated matmul weights for {len(linears)} linear layers")
    for (name, lin), key in zip(linears, mat_keys):
        w = inits[key].T
        if w.shape != tuple(lin.weight.shape):
            raise ValueError(f"{onnx_path}: {key} {inits[key].shape} does not fit {name} {tuple(lin.weight.shape)}")
        lin.weight.copy_(torch.from_numpy(w.copy()))
    folded_bias = {}
    for (name, conv, norm), wk, bk in zip(pairs, conv_keys[0::2], conv_keys[1::2]):
        w, b = inits[wk], inits[bk]
        if w.shape != tuple(conv.weight.shape) or b.shape != (conv.out_channels,):
            raise ValueError(f"{onnx_path}: {wk} {w.shape} does not fit {name} {tuple(conv.weight.shape)}")
        conv.weight.copy_(torch.from_numpy(w.copy()))
        norm.reset_running_stats()
        norm.weight.fill_(1.0)
        norm.bias.copy_(torch.from_numpy(b.copy()))
        folded_bias[id(norm)] = torch.from_numpy(b.copy())
    # The norms' statistics: the folded convolutions' outputs on the calibration clouds, in eval
    # mode layer by layer (each norm, once set, passes on what the .onnx passes on).
    x, s = (torch.from_numpy(np.asarray(a)) for a in calibration)
    model.eval()
    for _, conv, norm in pairs:
        seen = []
        hook = conv.register_forward_hook(lambda _m, _i, out: seen.append(out.detach()))
        model(x, s)
        hook.remove()
        out = torch.cat(seen)
        mean = out.mean(dim=(0, 2, 3, 4))
        var = out.var(dim=(0, 2, 3, 4), unbiased=False)
        norm.running_mean.copy_(mean)
        norm.running_var.copy_(var)
        norm.weight.copy_(torch.sqrt(var + norm.eps))
        norm.bias.copy_(mean + folded_bias[id(norm)])
    logits, params = (t.numpy() for t in model(x, s))
    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    in_name = sess.get_inputs()[0].name
    o_logits, o_params = sess.run(["logits", "params"], {in_name: x.numpy(), "size": s.numpy()})
    diff = float(max(np.abs(logits - o_logits).max(), np.abs(params - o_params).max()))
    if not diff <= TOLERANCE:
        raise ValueError(f"{onnx_path}: the loaded model differs from onnxruntime by {diff:.2e} (> {TOLERANCE})")
    return diff
