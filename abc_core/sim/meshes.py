"""Light copies of the station's meshes for the fast render profile. I2RT's STL files carry 164k triangles;
the CPU rasteriser spends most of each camera frame on them. Vertex clustering (merge the vertices in each cell
of a grid, drop the triangles that collapse) keeps the silhouettes at a few percent of the triangles."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np

STL_RECORD = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])


def read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A binary STL file as shared vertices (V, 3) and triangles (F, 3)."""
    raw = Path(path).read_bytes()
    count = int(np.frombuffer(raw, "<u4", 1, 80)[0])
    if len(raw) != 84 + count * STL_RECORD.itemsize:
        raise ValueError(f"{path}: not a binary STL file ({len(raw)} bytes for {count} triangles)")
    corners = np.frombuffer(raw, STL_RECORD, count, 84)["vertices"].reshape(-1, 3).astype(np.float64)
    vertices, index = np.unique(corners, axis=0, return_inverse=True)
    return vertices, index.reshape(-1, 3)


def cluster(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the vertices in each `cell`-sized grid cube into their mean; keep the triangles with three
    distinct corners, once each."""
    keys = np.floor((vertices - vertices.min(0)) / cell).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.ravel()
    merged = np.zeros((group.max() + 1, 3))
    np.add.at(merged, group, vertices)
    merged /= np.bincount(group)[:, None]
    tris = group[faces]
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    _, first = np.unique(np.sort(tris, axis=1), axis=0, return_index=True)
    tris = tris[np.sort(first)]  # one of each, with its original winding (the side it faces)
    used, compact = np.unique(tris, return_inverse=True)
    return merged[used], compact.reshape(-1, 3)


@cache
def light_mesh(path: str, target_faces: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """The STL at `path` clustered down to about `target_faces` triangles (never more than it has)."""
    vertices, faces = read_stl(Path(path))
    if len(faces) <= target_faces:
        return vertices, faces
    size = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    lo, hi = size / 1000, size / 4  # cell sizes bracketing the target; bisect in log space
    best = (vertices, faces)
    for _ in range(12):
        cell = float(np.sqrt(lo * hi))
        v, f = cluster(vertices, faces, cell)
        if len(f) > target_faces:
            lo = cell
        else:
            hi, best = cell, (v, f)
    return best
