"""A small Wavefront OBJ (+ MTL) reader.

trimesh 5.2 mis-reads negative (relative) OBJ face indices, so OBJ files are read
here instead. Supported: ``v`` (extra w / colour columns ignored), ``f`` with
positive or negative indices in the ``v``, ``v/vt``, ``v//vn`` and ``v/vt/vn``
forms, polygons (fan-triangulated), ``usemtl``, ``mtllib`` (``Kd`` colours),
line continuation with a trailing backslash. ``vt``/``vn``/``o``/``g``/``s`` and
the rest are ignored.

Errors are raised as :class:`ObjParseError` (a ``ValueError``) whose message names
the file and line; :mod:`sim.bases.mesh` turns them into ``MeshError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ObjData", "ObjParseError", "read_mtl_colors", "read_obj"]

# Material name given to faces that come before any ``usemtl``.
DEFAULT_MATERIAL = "default"


class ObjParseError(ValueError):
    """An OBJ or MTL file could not be parsed; the message names the file and line."""


@dataclass(frozen=True)
class ObjData:
    """Raw contents of an OBJ file, before any cleaning.

    Attributes:
        vertices: [file units], shape (vertex_count, 3), float64; every ``v`` line,
            referenced or not.
        faces: shape (face_count, 3), int64; 0-based vertex indices after fan
            triangulation of each polygon, in file order.
        face_material: shape (face_count,), int64; index into ``material_names``.
        material_names: names of the materials used by at least one face, in order
            of first use (``"default"`` for faces before any ``usemtl``).
        material_colors: shape (material_count, 3), float64 in 0..1; ``Kd`` from the
            ``mtllib`` files, NaN where a material has no ``Kd``.
        polygon_count: number of ``f`` statements (before triangulation).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    material_names: list[str]
    material_colors: np.ndarray
    polygon_count: int


def _logical_lines(text: str):
    """Yield (line_number, stripped_line) with comments removed and ``\\`` joined."""
    pending = ""
    start = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].rstrip()
        if not pending:
            start = number
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line = (pending + line).strip()
        pending = ""
        if line:
            yield start, line
    if pending.strip():
        yield start, pending.strip()


def read_mtl_colors(path: Path) -> dict[str, np.ndarray]:
    """Read the diffuse colours (``Kd``) of an MTL file.

    Args:
        path: the .mtl file.

    Returns:
        material name -> RGB float64 (3,) in 0..1 (clipped); materials without ``Kd``
        are present with NaN colour.

    Raises:
        ObjParseError: the file cannot be read or a ``Kd`` line is malformed.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ObjParseError(f"{path}: cannot read material library: {exc}") from exc
    colors: dict[str, np.ndarray] = {}
    current: str | None = None
    for number, line in _logical_lines(text):
        key, _, rest = line.partition(" ")
        if key == "newmtl":
            current = rest.strip()
            colors[current] = np.full(3, np.nan)
        elif key == "Kd" and current is not None:
            parts = rest.split()
            if parts and parts[0] in ("spectral", "xyz"):
                continue  # colour spaces we do not interpret: keep the grey default
            try:
                values = [float(p) for p in parts[:3]]
            except ValueError as exc:
                raise ObjParseError(f"{path}:{number}: bad Kd line {line!r}") from exc
            if len(values) == 1:
                values = values * 3
            if len(values) != 3:
                raise ObjParseError(f"{path}:{number}: Kd needs 1 or 3 numbers, got {line!r}")
            colors[current] = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    return colors


def _resolve_index(token: str, vertex_count: int, path: Path, number: int) -> int:
    """Turn one OBJ vertex reference (``7``, ``-3``, ``7/2/5``) into a 0-based index."""
    head = token.split("/", 1)[0]
    try:
        k = int(head)
    except ValueError as exc:
        raise ObjParseError(f"{path}:{number}: bad face vertex {token!r}") from exc
    if k > 0:
        index = k - 1
    elif k < 0:
        index = vertex_count + k  # relative: -1 is the last vertex defined so far
    else:
        raise ObjParseError(f"{path}:{number}: face index 0 is not valid in OBJ (1-based)")
    if index < 0 or index >= vertex_count:
        raise ObjParseError(
            f"{path}:{number}: face index {k} out of range ({vertex_count} vertices defined so far)"
        )
    return index


def read_obj(path: str | Path) -> ObjData:
    """Parse an OBJ file (and the MTL files it names with ``mtllib``).

    Args:
        path: the .obj file.

    Returns:
        The raw :class:`ObjData` (unreferenced vertices kept, degenerate faces kept).

    Raises:
        ObjParseError: unreadable file, malformed ``v``/``f`` line, face index out of
            range or zero, a face with fewer than 3 vertices.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ObjParseError(f"{path}: cannot read file: {exc}") from exc

    vertices: list[tuple[float, float, float]] = []
    tri_a: list[int] = []
    tri_b: list[int] = []
    tri_c: list[int] = []
    tri_mat: list[int] = []
    material_ids: dict[str, int] = {}
    mtl_files: list[Path] = []
    current = DEFAULT_MATERIAL
    polygon_count = 0

    for number, line in _logical_lines(text):
        key, _, rest = line.partition(" ")
        if key == "v":
            parts = rest.split()
            if len(parts) < 3:
                raise ObjParseError(f"{path}:{number}: vertex needs 3 coordinates: {line!r}")
            try:
                vertices.append((float(parts[0]), float(parts[1]), float(parts[2])))
            except ValueError as exc:
                raise ObjParseError(f"{path}:{number}: bad vertex {line!r}") from exc
        elif key == "f":
            tokens = rest.split()
            if len(tokens) < 3:
                raise ObjParseError(f"{path}:{number}: face needs at least 3 vertices: {line!r}")
            n = len(vertices)
            idx = [_resolve_index(t, n, path, number) for t in tokens]
            mat = material_ids.setdefault(current, len(material_ids))
            polygon_count += 1
            for i in range(1, len(idx) - 1):  # fan triangulation
                tri_a.append(idx[0])
                tri_b.append(idx[i])
                tri_c.append(idx[i + 1])
                tri_mat.append(mat)
        elif key == "usemtl":
            current = rest.strip() or DEFAULT_MATERIAL
        elif key == "mtllib":
            # Names may contain spaces only if the whole rest is one file; try both.
            whole = path.parent / rest.strip()
            if whole.is_file():
                mtl_files.append(whole)
            else:
                mtl_files.extend(path.parent / name for name in rest.split())
        # o, g, s, vt, vn, vp, l, p, ...: ignored

    library: dict[str, np.ndarray] = {}
    for mtl in mtl_files:
        if mtl.is_file():
            library.update(read_mtl_colors(mtl))
        # A missing .mtl is common in the wild; materials then get the grey default.

    names = list(material_ids)
    colors = np.array(
        [library.get(name, np.full(3, np.nan)) for name in names], dtype=np.float64
    ).reshape(len(names), 3)
    faces = np.stack(
        [np.asarray(tri_a, np.int64), np.asarray(tri_b, np.int64), np.asarray(tri_c, np.int64)],
        axis=1,
    ).reshape(-1, 3)
    return ObjData(
        vertices=np.asarray(vertices, dtype=np.float64).reshape(-1, 3),
        faces=faces,
        face_material=np.asarray(tri_mat, dtype=np.int64),
        material_names=names,
        material_colors=colors,
        polygon_count=polygon_count,
    )
