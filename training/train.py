"""Train SMA-Net or the PointNet-style baseline.

    python -m training.train --data DIR --val DIR --model smanet|pointnet \\
        --which furniture|robot --out runs/NAME --epochs E --time-budget-min M \\
        --batch B --threads 2 [--resume]

Adam 1e-3, x0.7 every max(1, E/10) epochs (the paper's 20-of-200 schedule,
scaled), on-the-fly augmentation (flip, rotation about Z, jitter), validation
on the as-scanned clouds of --val. Checkpoints runs/NAME/last.pt every epoch
and every --checkpoint-min minutes, best.pt by the validation score
(1 - accuracy) + Erm; --resume continues from last.pt. Log: runs/NAME/train.log.

Data-parallel on several processes (training/distributed.py; gloo on CPU, NCCL on CUDA):
    torchrun --nproc_per_node N -m training.train ... --batch B
--batch is the global batch (B / N per process); rank 0 validates, logs and writes the
checkpoints; the weights are those of one process at batch B.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import sys
import time

import numpy as np
import torch

from scan_to_cad.addon.errors import ScanToCADError
from scan_to_cad.addon.preprocess import resolve_settings

from . import distributed
from .baseline import PointNetBaseline
from .data import Layout, augment_for, concat_samples, layout_for, load_dataset, make_inputs
from .metrics import compute_metrics
from .model import SMANet, multitask_loss


def build_model(config: dict) -> torch.nn.Module:
    """Model from a checkpoint's config (kind, layout, hyper-parameters)."""
    layout = layout_for(config["which"])
    if layout.names != config["classes"]:
        raise SystemExit(f"registry classes {layout.names} differ from the checkpoint's {config['classes']}")
    hp = config["hparams"]
    if config["kind"] == "smanet":
        in_ch = len(config["preprocess"]["channels"])
        return SMANet(in_ch, len(layout.classes), layout.group_slices(), layout.p_total,
                      width=hp["width"], tokens=hp["tokens"], token_dim=hp["token_dim"])
    return PointNetBaseline(len(layout.classes), layout.group_slices(), layout.p_total)


class Logger:
    def __init__(self, path: str, enabled: bool = True):
        self.path, self.enabled = path, enabled  # only rank 0 logs

    def __call__(self, msg: str) -> None:
        if not self.enabled:
            return
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
        print(line, flush=True)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line + "\n")


def predict(model: torch.nn.Module, inputs: tuple[np.ndarray, np.ndarray], batch: int = 64,
            device: torch.device | str = "cpu"):
    """Batched no-grad forward -> logits (M, n), params (M, P_total) numpy."""
    model.eval()
    logits, params = [], []
    with torch.no_grad():
        for i in range(0, len(inputs[0]), batch):
            lo, pa = model(torch.from_numpy(inputs[0][i:i + batch]).to(device),
                           torch.from_numpy(inputs[1][i:i + batch]).to(device))
            logits.append(lo.cpu().numpy())
            params.append(pa.cpu().numpy())
    return np.concatenate(logits), np.concatenate(params)


def _plain(obj):
    """numpy scalars and arrays (metrics, history) as Python numbers and lists, so the checkpoint
    loads with weights_only=True; tensors, dicts, lists and Python values as they are."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    return obj


def save_checkpoint(path: str, state: dict) -> None:
    tmp = path + ".tmp"
    torch.save(_plain(state), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    """A checkpoint read with torch.load(weights_only=True): tensors and plain values only, so a
    hostile file cannot run code. Raises ScanToCADError for one that holds anything else."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ScanToCADError(f"Checkpoint {path} holds more than weights and plain values (refused, "
                             f"torch.load weights_only): {str(exc).splitlines()[0][:200]}") from None
    except (OSError, RuntimeError, EOFError) as exc:
        raise ScanToCADError(f"Checkpoint {path} is unreadable: {str(exc).splitlines()[0][:200]}") from None
    if not isinstance(ckpt, dict) or "config" not in ckpt:
        raise ScanToCADError(f"Checkpoint {path} is not a training checkpoint (no config)")
    return ckpt


def data_record(dirs: list[str]) -> str | list[str]:
    """The training data as recorded in the config: one absolute path, or a list of them."""
    paths = [os.path.abspath(d) for d in dirs]
    return paths[0] if len(paths) == 1 else paths


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, action="append",
                    help="training data set directory (mixed virtual/as-scanned); give it again to "
                         "train on several sets together (e.g. a fresh set added on --resume)")
    ap.add_argument("--val", required=True, help="validation data set directory (as-scanned clouds used)")
    ap.add_argument("--model", choices=("smanet", "pointnet"), default="smanet")
    ap.add_argument("--which", choices=("furniture", "robot"), default="furniture")
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=None, help="default 20; with --resume, extends the run")
    ap.add_argument("--time-budget-min", type=float, default=75.0,
                    help="stop gracefully after this much training time (total over resumes)")
    ap.add_argument("--batch", type=int, default=32, help="global batch (split over torchrun's processes)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads per process")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                    help="auto: CUDA where present, else the CPU")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init-onnx", default=None, metavar="MODEL.onnx",
                    help="start from a shipped model's weights (training.from_onnx; fine-tuning), not at random")
    ap.add_argument("--resume-lr", type=float, default=None,
                    help="with --resume: restart from this learning rate (the step decay then continues from it)")
    ap.add_argument("--checkpoint-min", type=float, default=10.0)
    ap.add_argument("--limit", type=int, default=None, help="use at most this many training samples")
    ap.add_argument("--val-limit", type=int, default=2000)
    ap.add_argument("--grid", type=int, default=None, help="voxel grid G (default: preprocess default)")
    ap.add_argument("--no-canonical-yaw", action="store_true")
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--n-points", type=int, default=1024, help="points per cloud for the baseline")
    ap.add_argument("--reg-weight", type=float, default=1.0, help="lambda_g for every group")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    d = distributed.setup(args.device)
    try:
        return _train(args, d)
    finally:
        distributed.teardown(d)


def _config(args: argparse.Namespace, last_path: str, log: Logger) -> tuple[dict | None, dict | None]:
    """(the run's config, the checkpoint it resumes from or None); (None, None) where
    --resume finds no checkpoint."""
    ckpt = None
    if args.resume:
        if not os.path.exists(last_path):
            log(f"--resume given but {last_path} does not exist")
            return None, None
        ckpt = load_checkpoint(last_path)
        config = ckpt["config"]
        # Settings added since the checkpoint was written are recorded with their values.
        config["preprocess"] = resolve_settings(config["preprocess"])
        config["augment"] = augment_for(config["which"]).__dict__
        if args.epochs:
            config["epochs"] = args.epochs
        if data_record(args.data) != config.get("data"):
            log(f"training data changes on resume: {config.get('data')} -> {data_record(args.data)}")
            # The sets trained on so far stay on record (the test-seed check reads them all).
            config.setdefault("data_history", []).append({"until_epoch": ckpt["epoch"], "data": config.get("data")})
            config["data"] = data_record(args.data)
        log(f"resuming from {last_path} at epoch {ckpt['epoch']} ({ckpt['elapsed_s'] / 60:.1f} min done)")
    else:
        pre = {}
        if args.grid:
            pre["grid"] = args.grid
        if args.no_canonical_yaw or args.which == "robot":
            # The robot's A1 is a rotation about Z: a canonical yaw would erase it.
            pre["canonical_yaw"] = False
        layout = layout_for(args.which)
        config = {"kind": args.model, "which": args.which, "classes": layout.names,
                  "param_slices": {n: list(s) for n, s in zip(layout.names, layout.slices)},
                  "groups": layout.groups, "preprocess": resolve_settings(pre),
                  "hparams": {"width": args.width, "tokens": 8, "token_dim": 32, "n_points": args.n_points},
                  "epochs": args.epochs or 20, "batch": args.batch, "lr": args.lr, "seed": args.seed,
                  "reg_weight": args.reg_weight, "time_budget_min": args.time_budget_min,
                  "data": data_record(args.data), "val": os.path.abspath(args.val),
                  "augment": augment_for(args.which).__dict__}
        if args.init_onnx:  # the shipped model's preprocessing and sizes, so that its weights fit
            from scan_to_cad.addon.model_files import read_json, sha256_of
            shipped = read_json(os.path.splitext(args.init_onnx)[0] + ".json", "Model metadata")["training"]
            if shipped.get("kind") != args.model or shipped.get("which") != args.which:
                raise SystemExit(f"{args.init_onnx} is a {shipped.get('kind')}/{shipped.get('which')} model, "
                                 f"not {args.model}/{args.which}")
            config["preprocess"] = resolve_settings(shipped["preprocess"])
            config["hparams"] = dict(shipped["hparams"])
            config["init_onnx"] = {"path": os.path.abspath(args.init_onnx), "sha256": sha256_of(args.init_onnx)}
    return config, ckpt


def _train(args: argparse.Namespace, d: distributed.Dist) -> int:
    os.makedirs(args.out, exist_ok=True)
    log = Logger(os.path.join(args.out, "train.log"), enabled=d.main)
    if args.batch % d.world:
        log(f"--batch {args.batch} does not split over {d.world} processes")
        return 2
    last_path = os.path.join(args.out, "last.pt")
    best_path = os.path.join(args.out, "best.pt")

    config, ckpt = _config(args, last_path, log)
    if config is None:
        return 2
    layout = layout_for(config["which"])
    settings = config["preprocess"]
    kind = config["kind"]
    n_points = config["hparams"]["n_points"]
    torch.manual_seed(config["seed"])
    model = build_model(config)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
    model = distributed.prepare_model(model, d)
    opt = torch.optim.Adam(model.parameters(), lr=config["lr"])
    step = max(1, round(config["epochs"] / 10))
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=step, gamma=0.7)
    start_epoch, best_score, elapsed0, history = 0, math.inf, 0.0, []
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        # The decay step follows the (possibly extended) epoch count, not the saved one.
        sched.step_size = step
        if args.resume_lr:
            for g in opt.param_groups:
                g["lr"] = args.resume_lr
            sched.base_lrs = [args.resume_lr] * len(opt.param_groups)
        start_epoch, best_score = ckpt["epoch"], ckpt["best_score"]
        elapsed0, history = ckpt["elapsed_s"], ckpt["history"]

    t_load = time.perf_counter()
    train = concat_samples([load_dataset(folder, layout, limit=args.limit) for folder in args.data])
    val = load_dataset(args.val, layout, only_scanned=True, limit=args.val_limit)
    val_inputs = make_inputs(val.points, kind, settings, n_points)
    config["data_manifest_settings"] = train.manifest.get("settings", {})
    log(f"{kind}/{config['which']}: {len(train.points)} training samples "
        f"({train.as_scanned.mean() * 100:.0f}% as-scanned), {len(val.points)} as-scanned validation; "
        f"{sum(p.numel() for p in model.parameters())} weights; loaded in {time.perf_counter() - t_load:.1f} s")

    if ckpt is None and config.get("init_onnx"):
        from .from_onnx import load_onnx_weights
        calibration = make_inputs(list(train.points[:256]), kind, settings, n_points)
        diff = load_onnx_weights(getattr(model, "module", model), config["init_onnx"]["path"], calibration)
        log(f"weights from {config['init_onnx']['path']} (torch - onnxruntime {diff:.1e} on 256 clouds)")

    aug = augment_for(config["which"])
    group_of_class = torch.tensor(layout.group_of_class)
    lambdas = [config["reg_weight"]] * len(layout.groups)
    epochs, budget_s = config["epochs"], args.time_budget_min * 60
    t0 = time.perf_counter()
    last_ckpt_t = t0

    def state(epoch: int) -> dict:
        return {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "epoch": epoch, "best_score": best_score, "elapsed_s": elapsed0 + time.perf_counter() - t0,
                "history": history, "config": config}

    def end_of_epoch(epoch: int, sums: dict, nb: int, t_ep: float) -> None:
        """Validate, record, checkpoint and log an epoch (rank 0)."""
        nonlocal best_score
        logits, params = predict(model, val_inputs, device=d.device)
        m = compute_metrics(val.cls, logits, params, val.raw, layout)
        score = (1.0 - m["accuracy"]) + m["Erm"]
        ep_s = time.perf_counter() - t_ep
        elapsed = elapsed0 + time.perf_counter() - t0
        done = epoch + 1 - start_epoch
        eta = min((epochs - epoch - 1) * (time.perf_counter() - t0) / done, max(budget_s - elapsed, 0))
        rec = {"epoch": epoch + 1, **{k: v / max(nb, 1) for k, v in sums.items()}, "val_acc": m["accuracy"],
               "val_Erm": m["Erm"], "val_Eam": m["Eam"], "lr": opt.param_groups[0]["lr"],
               "epoch_s": ep_s, "elapsed_min": elapsed / 60}
        history.append(rec)
        improved = score < best_score
        if improved:
            best_score = score
        st = state(epoch + 1)
        save_checkpoint(last_path, st)
        if improved:
            st["val_metrics"] = m
            save_checkpoint(best_path, st)
        parts_txt = " ".join(f"{k} {v / max(nb, 1):.4f}" for k, v in sums.items() if k != "loss")
        log(f"epoch {epoch + 1}/{epochs} loss {rec.get('loss', float('nan')):.4f} ({parts_txt}) "
            f"val_acc {m['accuracy']:.4f} val_Erm {m['Erm']:.4f} val_Eam {m['Eam']:.2f} lr {rec['lr']:.2e} "
            f"epoch {ep_s:.0f} s elapsed {elapsed / 60:.1f} min ETA {eta / 60:.1f} min{' *best' if improved else ''}")

    out_of_time = False
    per_rank = args.batch // d.world
    for epoch in range(start_epoch, epochs):
        full, share = distributed.epoch_order(len(train.points), config["seed"], epoch, d)
        n_batches = len(full) // args.batch if d.active or len(full) >= args.batch else 1
        model.train()
        t_ep = time.perf_counter()
        sums: dict[str, float] = {}
        nb = 0
        for k in range(n_batches):
            gidx = np.asarray(full[k * args.batch:(k + 1) * args.batch])  # the global batch
            idx = np.asarray(share[k * per_rank:(k + 1) * per_rank]) if d.active else gidx  # = gidx[rank::world]
            # one generator per sample and epoch: the same augmentation on whichever rank it lands
            clouds = [aug(train.points[j], np.random.default_rng([config["seed"], epoch, int(j)])) for j in idx]
            x, s = make_inputs(clouds, kind, settings, n_points)
            logits, params = model(torch.from_numpy(x).to(d.device), torch.from_numpy(s).to(d.device))
            totals = None
            if d.active:  # this rank's share of the global batch's loss
                totals = (len(gidx), np.bincount(group_of_class[train.cls[gidx]].numpy(),
                                                 minlength=len(layout.groups)).tolist())
            tgt = [torch.from_numpy(a[idx]).to(d.device) for a in (train.cls, train.target, train.mask)]
            loss, parts = multitask_loss(logits, params, *tgt, group_of_class.to(d.device), len(layout.groups),
                                         lambdas, totals=totals)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            now = time.perf_counter()
            # rank 0's clock decides for all, carried in the gradients' all-reduce
            out_of_time = distributed.sum_gradients(model, d, flag=float(elapsed0 + now - t0 >= budget_s))
            opt.step()
            nb += 1
            sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
            for key, v in parts.items():
                sums[key] = sums.get(key, 0.0) + v
            if out_of_time:
                break
            if d.main and now - last_ckpt_t >= args.checkpoint_min * 60:
                save_checkpoint(last_path, state(epoch))  # resumes at the start of this epoch
                last_ckpt_t = now
        sched.step()
        sums = distributed.all_sum(sums, d)  # the ranks' shares add up to the global batches' losses
        if d.main:
            end_of_epoch(epoch, sums, nb, t_ep)
            last_ckpt_t = time.perf_counter()
        distributed.barrier(d)
        if out_of_time:
            if d.main:
                log(f"time budget of {args.time_budget_min} min reached; stopped after epoch {epoch + 1} (partial)")
            break
    if not d.main:
        return 0
    with open(os.path.join(args.out, "history.json"), "w", encoding="utf-8") as fh:
        json.dump(history, fh, indent=1)
    log(f"done; best score {best_score:.4f}; checkpoints in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
