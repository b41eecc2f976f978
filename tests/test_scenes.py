"""Scene side: file loading and its errors, built-in scenes, name resolution, cache, cameras."""

import gzip
import os
from pathlib import Path

import numpy as np
import pytest

from rtecl import catalog, procedural
from rtecl.camera import Camera, camera_for, presets
from rtecl.errors import InputError
from rtecl.loaders import load_mesh_file

SHARED = Path(os.environ.get("RTECL_SCENES", "").split(os.pathsep)[0] or
              Path(__file__).resolve().parents[1].parent / "shared" / "scenes")

TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\n"


@pytest.fixture(autouse=True)
def _isolated(monkeypatch, tmp_path):
    monkeypatch.setenv("RTECL_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("RTECL_SCENES", raising=False)


def _write(path: Path, text) -> Path:
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def _one_line_error(fn, *args, contains: str) -> str:
    with pytest.raises(InputError) as info:
        fn(*args)
    msg = str(info.value)
    assert "\n" not in msg and contains in msg, msg
    return msg


# ---------------------------------------------------------------- loader errors


def test_missing_file(tmp_path):
    msg = _one_line_error(load_mesh_file, tmp_path / "absent.obj", contains="absent.obj")
    assert "no such file" in msg


def test_unknown_extension(tmp_path):
    msg = _one_line_error(load_mesh_file, _write(tmp_path / "m.stl", "solid"), contains="m.stl")
    assert ".obj" in msg and ".glb" in msg


@pytest.mark.parametrize("ext", ["obj", "ply", "glb", "gltf", "obj.gz"])
def test_garbage_file(tmp_path, ext):
    data = np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes()
    if ext.endswith(".gz"):
        data = gzip.compress(data)
    _one_line_error(load_mesh_file, _write(tmp_path / f"junk.{ext}", data), contains=f"junk.{ext}")


def test_not_gzip(tmp_path):
    _one_line_error(load_mesh_file, _write(tmp_path / "x.obj.gz", TRI_OBJ), contains="x.obj.gz")


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb"])
def test_truncated_file(tmp_path, fmt):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3)
    if fmt == "obj":
        data = "".join(f"v {x} {y} {z}\n" for x, y, z in mesh.vertices)
        data = (data + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in mesh.faces)).encode()
        cut = data.rfind(b" ", 0, len(data) - 20)  # in the middle of a face line
    else:
        data = mesh.export(file_type=fmt if fmt == "glb" else "ply", **({} if fmt == "glb" else {"encoding": "ascii"}))
        cut = len(data) * 2 // 3
    _one_line_error(load_mesh_file, _write(tmp_path / f"cut.{fmt}", data[:cut]), contains=f"cut.{fmt}")


def test_empty_mesh(tmp_path):
    msg = _one_line_error(load_mesh_file, _write(tmp_path / "e.obj", "# nothing\nv 0 0 0\n"), contains="e.obj")
    assert "no triangles" in msg
    _one_line_error(load_mesh_file, _write(tmp_path / "z.obj", ""), contains="z.obj")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_coordinate(tmp_path, value):
    text = TRI_OBJ.replace("v 0 0 1", f"v 0 {value} 1")
    msg = _one_line_error(load_mesh_file, _write(tmp_path / "n.obj", text), contains="n.obj")
    assert "vertex 4" in msg and "non-finite" in msg and value.lstrip("-") in msg


def test_face_index_out_of_range(tmp_path):
    msg = _one_line_error(load_mesh_file, _write(tmp_path / "r.obj", TRI_OBJ + "f 1 2 9\n"), contains="r.obj")
    assert "out of range" in msg


def test_all_degenerate(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 2\n"
    _one_line_error(load_mesh_file, _write(tmp_path / "d.obj", text), contains="d.obj")


# ---------------------------------------------------------------- loader results


def test_degenerate_dropped_and_counted(tmp_path):
    # Face 1 has two corners at the same position (vertices 1 and 5), face 4 collinear corners.
    text = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 0 0 0\nv 2 0 0\n"
            "f 1 2 3\nf 1 5 2\nf 1 2 4\nf 1 3 4\nf 1 2 6\n")
    s = load_mesh_file(_write(tmp_path / "deg.obj", text))
    assert s.input_triangles == 5 and s.dropped_degenerate == 2
    assert s.prim_ids.tolist() == [0, 2, 3]
    assert s.triangles.dtype == np.float32 and s.triangles.shape == (3, 3, 3)


def test_obj_syntax_variants(tmp_path):
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n"
            "f 1/1/1 2/1/1 3/1/1\nf -4 -2 -1\nf 1//1 3//1 4//1\n")
    s = load_mesh_file(_write(tmp_path / "syn.obj", text))
    assert s.triangle_count == 3
    np.testing.assert_array_equal(s.triangles[1], [[0, 0, 0], [1, 1, 0], [0, 1, 0]])
    quad = load_mesh_file(_write(tmp_path / "quad.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"))
    assert quad.triangle_count == 2  # a polygon goes through trimesh, which triangulates it


def test_gz_loads_like_plain(tmp_path):
    plain = load_mesh_file(_write(tmp_path / "m.obj", TRI_OBJ))
    packed = load_mesh_file(_write(tmp_path / "m.obj.gz", gzip.compress(TRI_OBJ.encode())))
    assert packed.name == plain.name == "m"
    np.testing.assert_array_equal(plain.triangles, packed.triangles)
    np.testing.assert_array_equal(plain.prim_ids, packed.prim_ids)


@pytest.mark.parametrize("ext", ["glb", "gltf"])
def test_gltf_instances_flattened(tmp_path, ext):
    import trimesh

    box = trimesh.creation.box(extents=(1, 1, 1))
    scene = trimesh.Scene()
    shifts = [(0.0, 0.0, 0.0), (5.0, 0.0, 0.0)]
    scene.add_geometry(box, geom_name="box", node_name="n0")
    for i, shift in enumerate(shifts[1:], start=1):
        m = np.eye(4)
        m[:3, 3] = shift
        scene.graph.update(frame_to=f"n{i}", matrix=m, geometry="box")  # a second instance
    path = tmp_path / f"two.{ext}"
    if ext == "glb":
        path.write_bytes(scene.export(file_type="glb"))
    else:
        for name, data in scene.export(file_type="gltf").items():
            (tmp_path / name).write_bytes(data)
        (tmp_path / "model.gltf").rename(path)
    s = load_mesh_file(path)
    assert len(s.instances) == 2 and s.triangle_count == 24
    assert {i.mesh for i in s.instances} == {s.instances[0].mesh}
    got = sorted(float(i.transform[0, 3]) for i in s.instances)
    assert got == [0.0, 5.0]
    for inst in s.instances:
        tris = s.triangles[inst.first:inst.first + inst.count]
        np.testing.assert_allclose(tris.reshape(-1, 3).mean(axis=0)[0], inst.transform[0, 3], atol=1e-5)


def test_single_mesh_one_identity_instance(tmp_path):
    s = load_mesh_file(_write(tmp_path / "m.obj", TRI_OBJ))
    assert len(s.instances) == 1
    inst = s.instances[0]
    assert (inst.first, inst.count) == (0, 3) and np.array_equal(inst.transform, np.eye(4))


# ---------------------------------------------------------------- built-in scenes


@pytest.mark.parametrize("name", sorted(procedural.BUILTIN_SCENES))
def test_builtin_deterministic_and_scaling(name):
    fn = procedural.BUILTIN_SCENES[name]
    small = 0.05 if name in ("room", "foliage") else 1.0
    a, b = fn(small), fn(small)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    np.testing.assert_array_equal(a.prim_ids, b.prim_ids)
    assert a.source == f"builtin:{name}" and a.name == name
    assert sum(i.count for i in a.instances) == a.input_triangles
    big = fn(small * 4)
    assert big.triangle_count > 2 * a.triangle_count


def test_room_default_size():
    assert procedural.DEFAULT_SCENE == "room"
    s = procedural.room()
    assert 100_000 <= s.triangle_count <= 300_000
    assert {i.mesh for i in s.instances} >= {"room", "table", "chair", "shelf"}
    tiny_room = procedural.room(0.002)
    assert 50 <= tiny_room.triangle_count <= 1000
    np.testing.assert_allclose(tiny_room.bounds[1], s.bounds[1])  # same world at every size


def test_sphere_is_watertight():
    s = procedural.sphere()
    assert s.triangle_count == 5120
    # Vertices identified bit for bit; then every edge must belong to exactly two triangles.
    _, vid = np.unique(s.triangles.reshape(-1, 3), axis=0, return_inverse=True)
    f = vid.reshape(-1, 3)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # every edge shared bit for bit by exactly two triangles


def test_cube_and_tiny_triangle_counts():
    # The cube: 6 faces of n^2 quads, n = round(sqrt(size)): 12 at size 1, 48 at size 4.
    assert procedural.cube().triangle_count == 12 and procedural.cube(4).triangle_count == 48
    # Tiny at size 1: the 4 m floor in cells of h = 4 m (one quad), each box's faces in cells of
    # h / 4 = 1 m (one quad a face, both boxes being at most 1 m): 2 + 12 + 12.
    assert procedural.tiny().triangle_count == 26


# ---------------------------------------------------------------- catalog


def test_load_scene_names():
    assert catalog.load_scene(None).name == procedural.DEFAULT_SCENE
    # The sphere's faces are cut n = round(16 sqrt(0.2)) = 7 times: 20 x 7^2 triangles.
    assert catalog.load_scene("sphere:0.2").triangle_count == 980


@pytest.mark.parametrize("spec", ["room:abc", "room:-1", "room:nan"])
def test_bad_size_suffix(spec):
    _one_line_error(catalog.load_scene, spec, contains=spec.split(":")[1])


def test_unknown_name_lists_builtins_and_folders(monkeypatch, tmp_path):
    monkeypatch.setenv("RTECL_SCENES", str(tmp_path))
    msg = _one_line_error(catalog.load_scene, "nosuchscene", contains="nosuchscene")
    assert all(n in msg for n in procedural.BUILTIN_SCENES) and str(tmp_path) in msg


def test_missing_path_through_catalog(tmp_path):
    _one_line_error(catalog.load_scene, str(tmp_path / "gone.ply"), contains="gone.ply: no such file")


def test_rtecl_scenes_order(monkeypatch, tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    first.mkdir()
    second.mkdir()
    _write(second / "thing.obj", TRI_OBJ)
    _write(second / "other.ply.gz", b"")
    monkeypatch.setenv("RTECL_SCENES", os.pathsep.join([str(first), str(second)]))
    assert catalog.load_scene("thing").source == str((second / "thing.obj").resolve())
    _write(first / "thing.obj.gz", gzip.compress(TRI_OBJ.replace("f 1 3 4\n", "").encode()))
    s = catalog.load_scene("thing")  # the first folder wins, whatever the suffix
    assert s.triangle_count == 2 and s.source.endswith("thing.obj.gz")
    names = catalog.scene_names_available()
    assert names[: len(procedural.BUILTIN_SCENES)] == list(procedural.BUILTIN_SCENES)
    assert "thing" in names and "other" in names
    assert catalog.load_scene(str(second / "thing.obj")).triangle_count == 3  # a plain path


def test_cache_roundtrip(monkeypatch, tmp_path):
    path = _write(tmp_path / "c.obj", TRI_OBJ)
    first = catalog.load_scene(str(path))
    entries = list((catalog.cache_dir() / "scenes").glob("*.npz"))
    assert len(entries) == 1 and catalog.cache_dir() == tmp_path / "cache"
    again = catalog.load_scene(str(path))
    np.testing.assert_array_equal(first.triangles, again.triangles)
    assert again.instances[0].mesh == first.instances[0].mesh
    assert (again.input_triangles, again.dropped_degenerate) == (first.input_triangles, first.dropped_degenerate)
    os.utime(path, ns=(1, 1))  # a changed mtime is a new key
    catalog.load_scene(str(path))
    assert len(list((catalog.cache_dir() / "scenes").glob("*.npz"))) == 2


# ---------------------------------------------------------------- cameras


def test_camera_rays():
    cam = Camera(eye=(0, 1, 5), target=(0, 1, 0), up=(0, 1, 0), fov_deg=60, width=8, height=4)
    r = cam.rays()
    assert r.dtype == np.float32 and r.shape == (32, 8)
    np.testing.assert_allclose(np.linalg.norm(r[:, 4:7], axis=1), 1, atol=1e-6)
    assert (r[:, 3] == 0).all() and np.isinf(r[:, 7]).all()
    # The plane z = 0, 5 in front of the eye, seen through a vertical field of 60 degrees: 4
    # square pixels span 2 x 5 tan 30 in y, so the pixel centres meet it on a grid of that
    # pitch centred on the target, row 0 at the top, column 0 at the left.
    pitch = 10 * np.tan(np.radians(30)) / 4
    row, col = np.divmod(np.arange(32), 8)
    hit = r[:, 0:3] + r[:, 4:7] * (-5 / r[:, 6:7])
    np.testing.assert_allclose(hit[:, 0], (col - 3.5) * pitch, atol=1e-5)
    np.testing.assert_allclose(hit[:, 1], 1 + (1.5 - row) * pitch, atol=1e-5)
    assert cam.rays(3, 2).shape == (6, 8)


def test_presets_cover_builtins_and_files():
    p = presets()
    assert set(procedural.BUILTIN_SCENES) | {"conference", "sponza", "sibenik", "bunny",
                                             "dragon_res2", "dragon_res3"} <= set(p)
    assert all(c.note for c in p.values())


@pytest.mark.parametrize("name", ["room"])
def test_interior_eye_inside(name):
    for size in (0.01, 1.0):
        s = procedural.BUILTIN_SCENES[name](size)
        lo, hi = s.bounds
        cam = camera_for(s)
        assert cam == presets()[name]
        assert (np.asarray(cam.eye) > lo).all() and (np.asarray(cam.eye) < hi).all()


def test_auto_camera_sees_scene(tmp_path):
    s = load_mesh_file(_write(tmp_path / "unnamed.obj", TRI_OBJ))
    cam = camera_for(s)
    lo, hi = s.bounds
    assert not ((np.asarray(cam.eye) > lo).all() and (np.asarray(cam.eye) < hi).all())
    # Every corner of the bounding box is in front of the eye and inside the field of view.
    forward = np.asarray(cam.target) - cam.eye
    forward /= np.linalg.norm(forward)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    to = corners - cam.eye
    cos = to @ forward / np.linalg.norm(to, axis=1)
    assert np.all(cos >= np.cos(np.radians(cam.fov_deg / 2)))
    r = cam.rays(9, 9)
    np.testing.assert_allclose(r[40, 4:7], (np.asarray(cam.target) - cam.eye) / np.linalg.norm(
        np.asarray(cam.target) - cam.eye), atol=1e-6)  # the centre pixel looks at the target


# ---------------------------------------------------------------- shared benchmark scenes


@pytest.mark.parametrize("name,triangles,dropped", [
    ("conference", 331_179, 53_627), ("sponza", 262_205, 1), ("sibenik", 75_284, None),
    ("bunny", 69_451, 0), ("dragon_res2", 202_520, 0), ("dragon_res3", 47_794, 0),
])
def test_shared_scene(monkeypatch, name, triangles, dropped):
    if not any(SHARED.glob(f"{name}.*")):
        pytest.skip(f"{name} is not in {SHARED}")
    monkeypatch.setenv("RTECL_SCENES", str(SHARED))
    s = catalog.load_scene(name)
    assert s.input_triangles == triangles
    if dropped is not None:
        assert s.dropped_degenerate == dropped
    lo, hi = s.bounds
    cam = camera_for(s)
    assert cam == presets()[name]
    if name in ("conference", "sponza", "sibenik"):  # interiors are seen from inside
        assert (np.asarray(cam.eye) > lo).all() and (np.asarray(cam.eye) < hi).all()
