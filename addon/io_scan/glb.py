"""The scan's offset in a binary glTF (.glb) at full precision: a root node whose translation
is the offset, in float64 as JSON numbers, above the nodes the exporter wrote.

Blender keeps object matrices in float32, so a survey offset of 5e6 m folded into them
moves the objects by decimetres; here the meshes and nodes keep the scan's local
coordinates and only the root node carries the offset (glTF numbers are JSON doubles).

Nothing here imports bpy.
"""
from __future__ import annotations

import json
import os
import struct
from typing import Sequence

import numpy as np

from ..errors import ScanToCADError

#: The root node's name and the key of its extras that hold the offset (z-up, the scan file's axes).
ROOT_NAME = "s2c_offset"
OFFSET_KEY = "s2c_offset"

_MAGIC, _JSON, _BIN = b"glTF", 0x4E4F534A, 0x004E4942


def read_glb(path: str) -> tuple[dict, list[tuple[int, bytes]]]:
    """A .glb's JSON and its chunks after the JSON one, as (type, bytes); ScanToCADError if
    the file is not a glTF 2.0 binary."""
    name = os.path.basename(path)
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 20 or data[:4] != _MAGIC:
        raise ScanToCADError(f"'{name}' is not a binary glTF file.")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2 or length != len(data):
        raise ScanToCADError(f"'{name}': glTF version {version}, {length} of {len(data)} bytes; not a glTF 2.0 binary.")
    chunks, pos = [], 12
    while pos + 8 <= len(data):
        size, kind = struct.unpack_from("<II", data, pos)
        if pos + 8 + size > len(data):
            raise ScanToCADError(f"'{name}' is truncated: a glTF chunk runs past the end of the file.")
        chunks.append((kind, data[pos + 8:pos + 8 + size]))
        pos += 8 + size
    if not chunks or chunks[0][0] != _JSON:
        raise ScanToCADError(f"'{name}': the first glTF chunk is not JSON.")
    try:
        doc = json.loads(chunks[0][1].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ScanToCADError(f"'{name}': the glTF JSON chunk is damaged ({exc}).") from None
    return doc, chunks[1:]


def write_glb(path: str, doc: dict, chunks: Sequence[tuple[int, bytes]]) -> None:
    """Write a .glb from its JSON and the chunks after it (atomically: a temporary file, renamed)."""
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)  # the JSON chunk is padded with spaces to 4 bytes
    body = [struct.pack("<II", len(text), _JSON), text]
    for kind, payload in chunks:
        payload += b"\0" * (-len(payload) % 4)
        body += [struct.pack("<II", len(payload), kind), payload]
    total = 12 + sum(len(b) for b in body)
    tmp = path + ".part"
    with open(tmp, "wb") as f:
        f.write(_MAGIC + struct.pack("<II", 2, total))
        for b in body:
            f.write(b)
    os.replace(tmp, path)


def set_root_offset(path: str, offset: Sequence[float]) -> None:
    """Put every root node of the .glb's scenes under one new root node that translates by
    `offset` (3,) float64, in the scan file's z-up axes (written y-up, as glTF is: (x, z, -y)),
    with the offset also in its extras. A zero offset leaves the file as it is."""
    off = np.asarray(offset, dtype=np.float64).reshape(3)
    if not np.isfinite(off).all():
        raise ScanToCADError(f"The scan's offset {off.tolist()} is not finite; cannot write it to glTF.")
    if not off.any():
        return
    doc, chunks = read_glb(path)
    nodes = doc.setdefault("nodes", [])
    root = len(nodes)
    x, y, z = (float(v) for v in off)
    nodes.append({"name": ROOT_NAME, "translation": [x, z, -y],
                  "extras": {OFFSET_KEY: [x, y, z], "s2c_offset_axes": "z-up, the scan file's own"}})
    children: list[int] = []
    for scene in doc.get("scenes", []):
        children += [c for c in scene.get("nodes", []) if c not in children]
        scene["nodes"] = [root]
    if children:
        nodes[root]["children"] = children
    write_glb(path, doc, chunks)


def node_world_translations(doc: dict) -> dict[str, np.ndarray]:
    """{node name: (3,) float64 world translation in glTF's y-up axes} for a glb's default
    scene, composing each node's translation/rotation/scale or matrix in float64."""
    nodes = doc.get("nodes", [])
    out: dict[str, np.ndarray] = {}

    def local(n: dict) -> np.ndarray:
        if "matrix" in n:
            return np.array(n["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
        qx, qy, qz, qw = n.get("rotation", [0.0, 0.0, 0.0, 1.0])
        r = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                      [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                      [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])
        m = np.eye(4)
        m[:3, :3] = r * np.asarray(n.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64)
        m[:3, 3] = n.get("translation", [0.0, 0.0, 0.0])
        return m

    def walk(i: int, parent: np.ndarray) -> None:
        m = parent @ local(nodes[i])
        out[nodes[i].get("name", str(i))] = m[:3, 3].copy()
        for c in nodes[i].get("children", []):
            walk(c, m)

    scenes = doc.get("scenes", [])
    for i in (scenes[doc.get("scene", 0)].get("nodes", []) if scenes else []):
        walk(i, np.eye(4))
    return out
