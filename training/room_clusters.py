"""Training data from synthetic rooms: each furniture instance's scan points, in the
data-set format of addon.datagen (shards + manifest), so the parameter stage can learn
from clouds seen in a room (several views, occlusion by other pieces, a floor under
them) beside the isolated as-scanned clouds.

    .venv-train/bin/python -m training.room_clusters OUT_DIR --seed 300000 --rooms 600 [--pipeline]

Rooms come from addon.rooms.make_room (seeds 300000.. by default: the benchmarks use
200000..299999). Two sources:
- truth (default, mode "room-instances"): an instance is cut out by the room's
  ground-truth labels and voxel-downsampled at the processing voxel size (about 1 s a
  room, the room's generation);
- pipeline (mode "room-pipeline"): the reconstruction's own first half
  (addon.reconstruct.segment) cuts the room into clusters, and each cluster's network
  cloud (addon.reconstruct.network_clouds: its points and the floor-band points under
  it, at most max_points_per_cluster) is kept where one instance holds at least
  PIPELINE_MIN_SHARE of its points and the cluster at least PIPELINE_MIN_COVER of the
  instance's. Segmentation errors (a leg cut off, clutter or a neighbour's edge
  joined) are then in the data as the reconstruction meets them. Clouds hold up to
  max_points_per_cluster points, the rest of the row NaN (the preprocessing skips
  non-finite rows). About 2-3 s a room.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from scan_to_cad.addon import rooms, scanner
from scan_to_cad.addon.datagen import write_manifest, write_npz
from scan_to_cad.addon.reconstruct import ReconstructSettings, network_clouds, segment, voxel_downsample
from scan_to_cad.addon.registry import MODEL_GROUPS, load_registry

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FORMAT_SETTINGS = {"mode": "room-instances", "sensor": "kinect"}
PIPELINE_MODE = "room-pipeline"
ROOM_MODES = (FORMAT_SETTINGS["mode"], PIPELINE_MODE)
PIPELINE_MIN_SHARE = 0.8   # of the cluster's points on one instance
PIPELINE_MIN_COVER = 0.5   # of that instance's points in the cluster


def default_n_points(pipeline: bool) -> int:
    """Points per cloud: 2048 as the isolated clouds; a pipeline cloud as many as the
    reconstruction hands the network (max_points_per_cluster)."""
    return ReconstructSettings().max_points_per_cluster if pipeline else 2048


def set_settings(seed: int, n_rooms: int, n_points: int, pipeline: bool) -> dict:
    """The manifest settings that tell one room-cloud data set from another (written by
    generate, compared by train_detail before it reuses a set)."""
    out = dict(FORMAT_SETTINGS, seed=int(seed), rooms=int(n_rooms), n_points=int(n_points))
    if pipeline:
        out.update(mode=PIPELINE_MODE, min_share=PIPELINE_MIN_SHARE, min_cover=PIPELINE_MIN_COVER)
    return out


def room_classes(reg) -> list:
    """The classes a room-cloud data set holds: the furniture model's, in registry order."""
    return [c for c in reg.classes if c.group in MODEL_GROUPS["furniture"]]


def instance_clouds(room, voxel: float, n_points: int, min_points: int, rng) -> list[tuple[int, np.ndarray]]:
    """(instance index, (n_points, 3) float32 cloud) of each instance with at least
    min_points points after voxel downsampling."""
    out = []
    for j in range(len(room.instances)):
        pts = room.points[room.labels == j].astype(np.float64)
        if len(pts) == 0:
            continue
        vox, _ = voxel_downsample(pts, voxel)
        if len(vox) < min_points:
            continue
        cloud, _ = scanner.resample(vox, n_points, rng)
        out.append((j, cloud.astype(np.float32)))
    return out


def pipeline_clouds(room, settings: ReconstructSettings, n_points: int) -> list[tuple[int, np.ndarray]]:
    """(instance index, (n_points, 3) float32 cloud, NaN rows after its points) of each
    cluster the reconstruction cuts out of `room` that is mostly one instance (see the
    module's docstring); the cloud is the levelled one the network gets."""
    seg = segment(room.points, settings)
    clouds, _ = network_clouds(seg, seg.built, np.random.default_rng(settings.seed))
    labels = np.asarray(room.labels)
    n_inst = np.bincount(labels[labels >= 0], minlength=len(room.instances))
    out = []
    for (_, _, local), cloud in zip(seg.built, clouds):
        # Judged on the cluster's own points (the floor-band points under it are floor).
        lab = labels[seg.valid_idx[local]]
        counts = np.bincount(lab[lab >= 0], minlength=len(room.instances))
        j = int(np.argmax(counts))
        if len(cloud) > n_points or counts[j] < PIPELINE_MIN_SHARE * len(local) or \
                counts[j] < PIPELINE_MIN_COVER * n_inst[j]:
            continue
        row = np.full((n_points, 3), np.nan, np.float32)
        row[:len(cloud)] = cloud
        out.append((j, row))
    return out


def generate(out_dir: str, seed: int, n_rooms: int, n_points: int = 2048, shard_size: int = 256,
             voxel: float | None = None, min_points: int | None = None, log=print,
             pipeline: bool = False) -> dict:
    from scan_to_cad.operators.templates import Evaluator

    reg = load_registry()
    classes = room_classes(reg)
    names = [c.name for c in classes]
    K = max(len(c.params) for c in classes)
    s = ReconstructSettings()
    voxel = s.voxel_size if voxel is None else voxel
    min_points = s.min_cluster_points if min_points is None else min_points
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng([seed, 1])
    buf: dict[str, list] = {"points": [], "class_index": [], "params": [], "room_seed": []}
    shards, total, t0 = [], 0, time.perf_counter()

    def flush():
        nonlocal buf
        if not buf["points"]:
            return
        m = len(buf["points"])
        params = np.full((m, K), np.nan, np.float32)
        for i, p in enumerate(buf["params"]):
            params[i, :len(p)] = p
        path = os.path.join(out_dir, f"shard_{len(shards):05d}.npz")
        write_npz(path, {"points": np.stack(buf["points"]), "class_index": np.array(buf["class_index"], np.int16),
                         "params": params, "as_scanned": np.ones(m, bool),
                         "room_seed": np.array(buf["room_seed"], np.int64)})
        shards.append({"file": os.path.basename(path), "count": m})
        buf = {k: [] for k in buf}

    with Evaluator(reg) as ev:
        for i in range(n_rooms):
            room = rooms.make_room(seed + i, ev, classes="furniture", registry=reg)
            cut = pipeline_clouds(room, s, n_points) if pipeline else \
                instance_clouds(room, voxel, n_points, min_points, rng)
            for j, cloud in cut:
                inst = room.instances[j]
                buf["points"].append(cloud)
                buf["class_index"].append(names.index(inst.class_name))
                buf["params"].append(np.asarray(inst.params, np.float32))
                buf["room_seed"].append(seed + i)
                total += 1
                if len(buf["points"]) >= shard_size:
                    flush()
            if (i + 1) % 50 == 0:
                el = time.perf_counter() - t0
                log(f"  {i + 1}/{n_rooms} rooms, {total} clouds, {el:.0f} s, ETA {el / (i + 1) * (n_rooms - i - 1):.0f} s",
                    flush=True)
    flush()
    manifest = write_manifest(out_dir, classes, reg,
                              dict(set_settings(seed, n_rooms, n_points, pipeline), voxel=float(voxel),
                                   min_points=int(min_points), shard_size=int(shard_size)),
                              shards)
    log(f"wrote {total} clouds from {n_rooms} rooms into {out_dir} in {time.perf_counter() - t0:.0f} s")
    return manifest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--seed", type=int, default=300000)
    ap.add_argument("--rooms", type=int, default=600)
    ap.add_argument("--n-points", type=int, default=None,
                    help="points per cloud (2048; --pipeline: the reconstruction's max_points_per_cluster)")
    ap.add_argument("--pipeline", action="store_true", help="clusters cut by the reconstruction, not by the truth")
    a = ap.parse_args(argv)
    generate(a.out_dir, a.seed, a.rooms, a.n_points or default_n_points(a.pipeline), pipeline=a.pipeline)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
