"""Procedural triangle meshes for the Mitsuba scenes, in plain numpy (no renderer import).

World units are camera pixels: x right, y up, z toward the camera, the image centred on the origin. Every
builder returns a :class:`MeshData` (vertices, triangles, optional uv and per-vertex colour); the scenes in
:mod:`cbm.synth.mitsuba3.scenes` combine them and hand them to Mitsuba. Faces wind counter-clockwise seen from
the side the normal points to (outward on closed shapes, up on height fields).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class MeshData:
    """One triangle mesh: ``vertices`` (V, 3) float32, ``faces`` (F, 3) uint32, optional ``uv`` (V, 2) and
    per-vertex ``color`` (V, 3) linear RGB reflectance."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    color: np.ndarray | None = None

    def flipped(self) -> MeshData:
        """The same surface facing the other way (faces wound the other way round)."""
        return MeshData(self.vertices, self.faces[:, ::-1].copy(), self.uv, self.color)


def compact(mesh: MeshData) -> MeshData:
    """The mesh without vertices no face uses (left behind by splitting or cutting holes)."""
    used = np.zeros(len(mesh.vertices), bool)
    used[mesh.faces.ravel()] = True
    if used.all():
        return mesh
    remap = np.cumsum(used) - 1
    return MeshData(mesh.vertices[used], remap[mesh.faces].astype(np.uint32),
                    None if mesh.uv is None else mesh.uv[used], None if mesh.color is None else mesh.color[used])


def merge(meshes: list[MeshData]) -> MeshData:
    """One mesh from several (colours and uvs kept only when every part has them)."""
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes])
    faces = np.concatenate([m.faces.astype(np.int64) + o for m, o in zip(meshes, offs[:-1], strict=True)])
    uv = np.concatenate([m.uv for m in meshes]) if all(m.uv is not None for m in meshes) else None  # type: ignore[misc]
    col = np.concatenate([m.color for m in meshes]) if all(m.color is not None for m in meshes) else None  # type: ignore[misc]
    return MeshData(np.concatenate([m.vertices for m in meshes]).astype(np.float32), faces.astype(np.uint32),
                    None if uv is None else uv.astype(np.float32), None if col is None else col.astype(np.float32))


def _grid_faces(rows: int, cols: int, wrap_cols: bool = False) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (row-major), counter-clockwise for a grid whose
    column index grows along +u and row index along +v with u x v pointing out."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    if wrap_cols:
        idx = np.concatenate([idx, idx[:, :1]], axis=1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.uint32)


def height_field(height: np.ndarray, extent: float, color: np.ndarray | None = None) -> MeshData:
    """A height field sampled on a square grid over [-extent, extent]^2 (``height[row]`` at +y first, i.e.
    row 0 at the top as in an image), with uv = (x, y) in world units (brushing runs along u = x)."""
    n_rows, n_cols = height.shape
    xs = np.linspace(-extent, extent, n_cols)
    ys = np.linspace(extent, -extent, n_rows)
    xx, yy = np.meshgrid(xs, ys)
    v = np.stack([xx.ravel(), yy.ravel(), height.ravel()], 1).astype(np.float32)
    # rows go down (-y): a row-major grid's u x v points down, so wind the other way
    faces = _grid_faces(n_rows, n_cols)[:, ::-1].copy()
    uv = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float32)
    col = None if color is None else color.reshape(-1, 3).astype(np.float32)
    return MeshData(v, faces, uv, col)


def tube(path: np.ndarray, radius: tuple[float, float], sides: int = 12,
         color: np.ndarray | None = None) -> MeshData:
    """A closed-section tube swept along ``path`` (P, 3): an elliptical cross-section with semi-axes
    ``radius = (across, vertical)``, the vertical axis kept close to +z (threads lying on a surface).
    ``color`` is (P, 3) (per ring) or None. The ends are left open (threads run out of the image)."""
    path = np.asarray(path, np.float64)
    t = np.gradient(path, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(t, up)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    vert = np.cross(side, t)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ca, sa = np.cos(ang), np.sin(ang)
    ring = (radius[0] * ca[None, :, None] * side[:, None, :] + radius[1] * sa[None, :, None] * vert[:, None, :])
    v = (path[:, None, :] + ring).reshape(-1, 3)
    faces = _grid_faces(len(path), sides, wrap_cols=True)
    # ring index grows along t, angle from side to vert: side x vert = -t ... wind so normals point out
    e1 = v[faces[:, 1]] - v[faces[:, 0]]
    e2 = v[faces[:, 2]] - v[faces[:, 0]]
    centre = path.repeat(sides, axis=0)[faces[:, 0]]
    if np.mean(np.einsum("ij,ij->i", np.cross(e1, e2), v[faces[:, 0]] - centre)) < 0:
        faces = faces[:, ::-1].copy()
    col = None if color is None else np.repeat(np.asarray(color, np.float32), sides, axis=0)
    return MeshData(v.astype(np.float32), faces.astype(np.uint32), None, col)


def sphere(rings: int = 16, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A unit UV sphere: (V, 3) vertices and outward (F, 3) faces, poles included once each."""
    th = np.linspace(0, np.pi, rings + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    v = np.stack([(st * np.cos(ph)).ravel(), (st * np.sin(ph)).ravel(), np.repeat(ct, segments, 1).ravel()], 1)
    v = np.concatenate([[[0.0, 0.0, 1.0]], v, [[0.0, 0.0, -1.0]]])
    body = _grid_faces(rings - 1, segments, wrap_cols=True) + 1
    top = np.stack([np.zeros(segments, int), 1 + (np.arange(segments) + 1) % segments, 1 + np.arange(segments)], 1)
    last = 1 + (rings - 2) * segments
    south = len(v) - 1
    bot = np.stack([np.full(segments, south), last + np.arange(segments), last + (np.arange(segments) + 1) % segments],
                   1)
    faces = np.concatenate([top, body, bot]).astype(np.int64)
    e = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    out = np.einsum("ij,ij->i", e, v[faces].mean(axis=1)) < 0
    faces[out] = faces[out][:, ::-1]
    return v, faces


def _smooth_noise(rng: np.random.Generator, dirs: np.ndarray, waves: int, scale: float) -> np.ndarray:
    """A smooth random function on the unit sphere: a sum of random plane waves in the direction."""
    k = rng.standard_normal((waves, 3)) * scale
    ph = rng.uniform(0, 2 * np.pi, waves)
    return np.sin(dirs @ k.T + ph).sum(axis=1) / np.sqrt(waves)


def pebble(rng: np.random.Generator, centre: np.ndarray, radii: np.ndarray, bumpiness: float = 0.12,
           rings: int = 14, segments: int = 20) -> MeshData:
    """A randomly oriented, lumpy ellipsoid: a stone with undercuts where it bulges over its footprint."""
    v, f = sphere(rings, segments)
    r = 1.0 + bumpiness * _smooth_noise(rng, v, 6, 2.0)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    p = (v * r[:, None] * radii) @ q.T + centre
    return MeshData(p.astype(np.float32), f.astype(np.uint32), None, None)


def plate_with_holes(extent: float, step: float, holes: np.ndarray, height: np.ndarray | None = None) -> MeshData:
    """A flat plate at z = 0 (or a height field ``height`` on its grid) over [-extent, extent]^2 with circular
    holes ``holes`` (K, 3: x, y, radius): grid vertices near a hole's edge are pulled onto the circle and
    triangles inside a hole are dropped."""
    n = int(round(2 * extent / step)) + 1
    hf = height_field(np.zeros((n, n), np.float32) if height is None else height, extent)
    v = hf.vertices.astype(np.float64).copy()
    inside = np.zeros(len(v), bool)
    for x, y, r in holes:
        d = np.hypot(v[:, 0] - x, v[:, 1] - y)
        near = (d < r + 0.5 * step) & (d > 1e-9)
        v[near, 0] = x + (v[near, 0] - x) * r / d[near]
        v[near, 1] = y + (v[near, 1] - y) * r / d[near]
        v[near, 2] = 0.0
        inside |= d < r - 0.5 * step
    cen = v[hf.faces].mean(axis=1)
    keep = ~inside[hf.faces].any(axis=1)
    for x, y, r in holes:
        keep &= np.hypot(cen[:, 0] - x, cen[:, 1] - y) > r * 0.999
    return MeshData(v.astype(np.float32), hf.faces[keep], hf.uv, None)


def cavity(centre_xy: tuple[float, float], opening: float, radius: float, rings: int = 18,
           segments: int = 28) -> MeshData:
    """The inside of a spherical pore of ``radius`` whose cap above z = 0 is cut off at the circular opening
    of radius ``opening`` < ``radius``: the wall undercuts the opening (it widens below the surface). Faces
    point into the pore."""
    zc = -np.sqrt(max(radius**2 - opening**2, 0.0))
    cut = np.arccos(np.clip(-zc / radius, -1, 1))  # polar angle of the rim
    th = np.linspace(cut, np.pi, rings + 1)[:-1]
    ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    v = np.stack([(st * np.cos(ph)).ravel(), (st * np.sin(ph)).ravel(), np.repeat(ct, segments, 1).ravel()], 1)
    v = np.concatenate([v, [[0.0, 0.0, -1.0]]])
    body = _grid_faces(rings, segments, wrap_cols=True)
    last = (rings - 1) * segments
    south = len(v) - 1
    bot = np.stack([np.full(segments, south), last + np.arange(segments), last + (np.arange(segments) + 1) % segments],
                   1)
    faces = np.concatenate([body, bot]).astype(np.int64)
    e = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    outward = np.einsum("ij,ij->i", e, v[faces].mean(axis=1)) > 0
    faces[outward] = faces[outward][:, ::-1]  # face the pore's centre
    p = v * radius + np.array([centre_xy[0], centre_xy[1], zc])
    p[:-1][:segments, 2] = 0.0  # the rim exactly on the plate
    return MeshData(p.astype(np.float32), faces.astype(np.uint32), None, None)
