"""Mesh files (OBJ, PLY, glTF, GLB, each optionally gzipped) to a flat world-space ``Scene``.

Plain OBJ files (``v``/``f`` lines with triangles, the benchmark scenes) go through a vectorised
parser of our own: trimesh drops unreferenced vertices and silently skips broken face lines,
which would hide truncated files and misnumber vertices in error messages. Every other file goes
through trimesh with ``process=False`` so that faces keep their file order.
"""

from __future__ import annotations

import gzip
import io
import logging
import re
import warnings
import zlib
from pathlib import Path

import numpy as np

from rtecl.errors import InputError
from rtecl.scene import Instance, Scene

FORMATS = ("obj", "ply", "gltf", "glb")
SUFFIXES = tuple(f".{f}" for f in FORMATS) + tuple(f".{f}.gz" for f in FORMATS)

# OBJ statements that carry no geometry we need (materials, groups, smoothing, uv, normals).
_OBJ_IGNORED = {b"#", b"vt", b"vn", b"o", b"g", b"s", b"usemtl", b"mtllib"}


def split_suffix(path: str | Path) -> tuple[str, str, bool] | None:
    """(scene name, format, gzipped) of a file name such as ``dragon.ply.gz``; None if unsupported."""
    name = Path(path).name
    lower = name.lower()
    gz = lower.endswith(".gz")
    inner = lower[:-3] if gz else lower
    for fmt in FORMATS:
        if inner.endswith("." + fmt):
            return name[: len(inner) - len(fmt) - 1], fmt, gz
    return None


def load_mesh_file(path: str | Path, name: str | None = None) -> Scene:
    """Load a mesh file as a ``Scene`` (name defaults to the file name without extensions).

    Scene graphs (glTF/GLB) are flattened with their transforms, one ``Instance`` per placement;
    any other file gives one ``Instance`` with the identity transform. Zero-area triangles are
    dropped and counted; ``prim_ids`` keep the flattened file index. Every problem with the file
    raises ``InputError`` with one line naming the file.
    """
    path = Path(path)
    parts = split_suffix(path)
    if parts is None:
        raise InputError(f"{path}: unknown mesh format (supported: {', '.join(SUFFIXES)})")
    base, fmt, gz = parts
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    data = _read(path, gz)
    meshes = _parse(path, data, fmt)
    return _build_scene(path, name or base, meshes)


def _read(path: Path, gz: bool) -> bytes:
    try:
        data = path.read_bytes()
        return gzip.decompress(data) if gz else data
    except (OSError, EOFError, zlib.error) as e:
        raise InputError(f"{path}: cannot read: {_short(e)}") from None


def _short(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= 120 else text[:117] + "..."


# -- parsing: a list of (mesh name, vertices (V,3) float64, faces (F,3) int64, transform (4,4))


def _parse(path: Path, data: bytes, fmt: str) -> list:
    if fmt == "obj":
        simple = _parse_simple_obj(path, data)
        if simple is not None:
            return [(path.name, *simple, np.eye(4))]
    meshes = _parse_trimesh(path, data, fmt)
    if fmt == "ply":
        _check_ply_counts(path, data, meshes)
    if fmt == "obj" and not any(len(f) for _, _, f, _ in meshes):
        _raise_foreign_line(path, data)  # trimesh skips lines it does not know, e.g. of a binary file
    return meshes


def _parse_simple_obj(path: Path, data: bytes):
    """(vertices, faces) of an OBJ whose faces are all triangles, or None to hand it to trimesh."""
    lines = data.splitlines()
    other = {ln.split(None, 1)[0] for ln in lines if ln[:2] not in (b"v ", b"f ") and ln.strip()}
    if any(k not in _OBJ_IGNORED and not k.startswith(b"#") for k in other):
        return None  # other statements (lines, curves) or odd spacing such as "v\t1 2 3"
    v_rows = [i for i, ln in enumerate(lines) if ln[:2] == b"v "]
    f_rows = [i for i, ln in enumerate(lines) if ln[:2] == b"f "]
    verts = _rows_of_3(path, lines, v_rows, np.float64, "a vertex needs 3 coordinates")
    faces = _rows_of_3(path, lines, f_rows, np.int64, "a face needs at least 3 vertices")
    if verts is None or faces is None:
        return None  # vertex colours or polygons: trimesh's job
    # Negative indices count back from the last vertex defined before the face line.
    v_before = np.searchsorted(np.asarray(v_rows, np.int64), np.asarray(f_rows, np.int64))
    faces = np.where(faces < 0, faces + v_before[:, None], faces - 1)
    bad = np.flatnonzero(((faces < 0) | (faces >= len(verts))).any(axis=1))
    if len(bad):
        raise InputError(f"{path}: line {f_rows[bad[0]] + 1}: face index out of range "
                         f"(the file has {len(verts)} vertices)")
    return verts, faces


def _rows_of_3(path: Path, lines: list, rows: list, dtype, short_msg: str):
    """The numbers of the lines `rows` (keyword stripped) as an (N, 3) array.

    None when a line has more than 3 numbers; InputError naming the line when one has fewer or
    holds something that is not a number. For faces only the position index of `v/vt/vn` counts.
    """
    if not rows:
        return np.zeros((0, 3), dtype)
    text = b"\n".join(lines[i][2:] for i in rows) + b"\n"
    if dtype is np.int64 and b"/" in text:
        text = re.sub(rb"/[^\s]*", b"", text)
    counts = _tokens_per_line(text, len(rows))
    if (counts > 3).any():
        return None
    short = np.flatnonzero(counts < 3)
    if len(short):
        raise InputError(f"{path}: line {rows[short[0]] + 1}: {short_msg} (truncated file?)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            flat = np.fromstring(text, sep=" ", dtype=dtype)
    except ValueError:
        flat = None
    if flat is None or flat.size != 3 * len(rows):
        _raise_bad_number(path, lines, rows, dtype)
    return flat.reshape(-1, 3)


def _tokens_per_line(text: bytes, n_lines: int) -> np.ndarray:
    buf = np.frombuffer(text, np.uint8)
    space = (buf == 32) | (buf == 9) | (buf == 13) | (buf == 10) | (buf == 11) | (buf == 12)
    starts = np.flatnonzero(~space & np.concatenate(([True], space[:-1])))
    ends = np.flatnonzero(buf == 10)  # text ends with a newline, so each line has one
    return np.diff(np.searchsorted(starts, ends), prepend=0)[:n_lines]


def _raise_bad_number(path: Path, lines: list, rows: list, dtype) -> None:
    # The slow per-line search runs only for a broken file, to name the line.
    parse = float if dtype is np.float64 else (lambda t: int(t.split(b"/")[0]))
    for i in rows:
        for token in lines[i].split()[1:]:
            try:
                parse(token)
            except ValueError:
                raise InputError(f"{path}: line {i + 1}: cannot parse as OBJ: "
                                 f"{token[:30].decode(errors='replace')!r} is not a number") from None
    raise InputError(f"{path}: cannot parse as OBJ")


_OBJ_STATEMENTS = _OBJ_IGNORED | {b"v", b"f", b"vp", b"l", b"p", b"cstype", b"deg", b"curv", b"surf",
                                  b"parm", b"end", b"usemap", b"maplib", b"lod", b"bevel", b"c_interp",
                                  b"d_interp", b"trim", b"hole", b"scrv", b"sp", b"con", b"bmat", b"step"}


def _raise_foreign_line(path: Path, data: bytes) -> None:
    for i, ln in enumerate(data.splitlines()):
        key = ln.split(None, 1)[0] if ln.strip() else b"#"
        if key not in _OBJ_STATEMENTS and not key.startswith(b"#"):
            text = ln[:30].decode(errors="replace")
            raise InputError(f"{path}: cannot parse as OBJ: line {i + 1}: {text!r} is not an OBJ statement")


def _parse_trimesh(path: Path, data: bytes, fmt: str) -> list:
    import trimesh  # deferred: importing trimesh costs ~0.3 s that built-in scenes never need

    logging.getLogger("trimesh").setLevel(logging.ERROR)
    try:
        loaded = trimesh.load_scene(
            io.BytesIO(data),
            file_type=fmt,
            resolver=trimesh.resolvers.FilePathResolver(str(path)),
            process=False,
        )
        meshes = []
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry[geom_name]
            if not isinstance(geom, trimesh.Trimesh):
                continue  # point clouds and paths have no triangles
            faces = np.asarray(geom.faces, np.int64).reshape(-1, 3)
            meshes.append((geom_name, np.asarray(geom.vertices, np.float64).reshape(-1, 3), faces,
                           np.asarray(transform, np.float64)))
    except InputError:
        raise
    except Exception as e:  # trimesh raises anything from KeyError to struct.error on bad input
        raise InputError(f"{path}: cannot parse as {fmt.upper()}: {_short(e)}") from None
    for geom_name, verts, faces, _ in meshes:
        if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
            raise InputError(f"{path}: mesh {geom_name!r}: face index out of range "
                             f"(the mesh has {len(verts)} vertices)")
    return meshes


def _check_ply_counts(path: Path, data: bytes, meshes: list) -> None:
    # trimesh reads a truncated ASCII PLY without complaint; its header says what should be there.
    head = data[: data.find(b"end_header")] if b"end_header" in data[:65536] else b""
    declared = dict(re.findall(rb"element\s+(\w+)\s+(\d+)", head))
    n_verts = sum(len(v) for _, v, _, _ in meshes)
    n_tris = sum(len(f) for _, _, f, _ in meshes)
    want_v, want_f = int(declared.get(b"vertex", 0)), int(declared.get(b"face", 0))
    if n_verts < want_v or n_tris < want_f:
        raise InputError(f"{path}: truncated PLY: the header declares {want_v} vertices and {want_f} "
                         f"faces, the file holds {n_verts} and {n_tris}")


# -- flattening


def _build_scene(path: Path, name: str, meshes: list) -> Scene:
    instances, chunks, first, objects = [], [], 0, {}
    for geom_name, verts, faces, transform in meshes:
        finite = np.isfinite(verts).all(axis=1)
        if not finite.all():
            bad = int(np.flatnonzero(~finite)[0])
            value = verts[bad][~np.isfinite(verts[bad])][0]
            where = "" if len(meshes) == 1 else f"mesh {geom_name!r} "
            raise InputError(f"{path}: {where}vertex {bad + 1} has a non-finite coordinate ({value})")
        if not len(faces):
            continue
        world = verts @ transform[:3, :3].T + transform[:3, 3]
        chunks.append(world[faces])
        objects.setdefault(str(geom_name), verts[faces].astype(np.float32))
        instances.append(Instance(mesh=str(geom_name), transform=transform.copy(), first=first, count=len(faces)))
        first += len(faces)
    if not chunks:
        raise InputError(f"{path}: the mesh has no triangles")
    return scene_from_triangles(name, str(path), np.concatenate(chunks), instances, label=str(path),
                                objects=objects)


def scene_from_triangles(name: str, source: str, triangles: np.ndarray, instances=(), label=None,
                         objects=None, emission=None) -> Scene:
    """A ``Scene`` of world-space triangles ((T, 3, 3), any float dtype) in input order.

    Casts to float32, drops the zero-area triangles (``degenerate``) and numbers the rest by their
    input index. ``label`` (default: the name) starts error messages. ``emission``: each input
    triangle's emitted radiance, or None.
    """
    label = label or name
    with np.errstate(over="ignore", invalid="ignore"):
        tris = np.asarray(triangles).astype(np.float32)
    if not np.isfinite(tris).all():
        bad = int(np.flatnonzero(~np.isfinite(tris).all(axis=(1, 2)))[0])
        raise InputError(f"{label}: triangle {bad} has a coordinate outside the float32 range")
    keep = ~degenerate(tris)
    if not keep.any():
        raise InputError(f"{label}: all {len(tris)} triangles have zero area")
    return Scene(
        name=name,
        source=source,
        triangles=np.ascontiguousarray(tris[keep]),
        prim_ids=np.flatnonzero(keep).astype(np.int32),
        input_triangles=len(tris),
        dropped_degenerate=int(len(tris) - keep.sum()),
        instances=tuple(instances),
        objects=dict(objects or {}),
        emission=None if emission is None else np.asarray(emission, np.float32)[keep],
    )


def degenerate(tris: np.ndarray) -> np.ndarray:
    """Mask of zero-area triangles: the float64 cross product of the float32 edges is exactly 0.

    Products of float32 values are exact in float64, so this is exactly "the edges are parallel
    in float32", the case an intersector cannot handle.
    """
    e1 = (tris[:, 1] - tris[:, 0]).astype(np.float64)
    e2 = (tris[:, 2] - tris[:, 0]).astype(np.float64)
    return ~np.cross(e1, e2).any(axis=1)
