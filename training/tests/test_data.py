"""training.data reads a data set of single frames in camera axes (generate --coords camera)
back in template space, by each sample's first sensor pose."""
from __future__ import annotations

import json
import os

import numpy as np

from scan_to_cad.addon import datagen, scanner

from training.data import layout_for, load_dataset, write_synthetic_dataset


def test_camera_frames_are_levelled_back(tmp_path):
    layout = layout_for("furniture")
    plain = str(tmp_path / "plain")
    write_synthetic_dataset(plain, layout, per_class=2, seed=3, n_points=128)
    with np.load(os.path.join(plain, "shard_00000.npz")) as z:
        arrays = {k: z[k] for k in z.files}
    rng = np.random.default_rng(0)
    m = len(arrays["points"])
    poses = np.full((m, 3, 4, 4), np.nan, np.float32)
    cam = np.empty_like(arrays["points"])
    for j in range(m):  # each sample seen by a tilted camera somewhere around it
        eye = [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0.5, 2.0)]
        pose = scanner.look_at(eye, rng.normal(0, 0.2, 3) + [0, 0, 0.4])
        poses[j, 0] = pose
        cam[j] = scanner.to_camera(arrays["points"][j], pose.astype(np.float32).astype(np.float64))
    folder = tmp_path / "camera"
    folder.mkdir()
    datagen.write_npz(str(folder / "shard_00000.npz"), dict(arrays, points=cam, sensor_poses=poses))
    with open(os.path.join(plain, "manifest.json"), encoding="utf-8") as fh:
        manifest = json.load(fh)
    manifest["settings"]["coords"] = "camera"
    (folder / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    a, b = load_dataset(plain, layout), load_dataset(str(folder), layout)
    assert not np.allclose(cam[0], arrays["points"][0], atol=0.1)
    for p, q in zip(a.points, b.points):
        assert np.abs(p - q).max() < 1e-4
    assert np.array_equal(a.cls, b.cls) and np.array_equal(a.target, b.target)
