"""The command line: every command runs, bad input gives one line and exit status 2."""

import json

import numpy as np
import pytest

from rtecl.cli import main
from rtecl.imagefile import read_image


def run(capsys, *args):
    try:
        main(list(args))
        code = 0
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(code, err):
    assert code == 2
    lines = [l for l in err.splitlines() if l.strip() and not l.startswith("AO")]
    assert len(lines) == 1 and lines[0].startswith("rtecl: error:"), err
    assert "Traceback" not in err
    return lines[0]


def test_devices(capsys):
    code, out, _ = run(capsys, "devices")
    assert code == 0 and "0:" in out and "compute units" in out and "(default)" in out


def test_unknown_device(capsys):
    code, _, err = run(capsys, "devices")
    code, _, err = run(capsys, "render", "--scene", "tiny", "--device", "no-such-gpu", "--out", "x.png")
    assert "no-such-gpu" in one_line_error(code, err)
    code, _, err = run(capsys, "render", "--scene", "tiny", "--device", "99", "--out", "x.png")
    assert "99" in one_line_error(code, err)


def test_scene_info(capsys, tmp_path):
    code, out, _ = run(capsys, "scene", "info", "tiny", "--json", str(tmp_path / "i.json"))
    assert code == 0
    info = json.loads((tmp_path / "i.json").read_text())
    # Every structure; no two-level ones, as tiny shares no mesh.
    assert list(info["accels"]) == ["bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh"]
    for accel in info["accels"]:
        assert f"\n{accel:6} " in out
    assert info["triangles"] > 0 and info["accels"]["bkd"]["leaves"] == info["triangles"]
    assert info["accels"]["bkd16"]["bytes"] < info["accels"]["bkd"]["bytes"]
    assert info["accels"]["cwbvh"]["params"]["max_leaf_size"] == 3
    for method in ("cost", "greedy", "merged"):
        tl = info["accels"]["nbvh"]["treelets"][method]
        assert tl["treelets"] >= 1 and 0 < tl["mean_fill"] <= 1 and tl["bytes_p25"] <= tl["bytes_p75"]
        assert f"{method:6} treelets of 32 kB" in out


def test_scene_info_two_level_and_indexed(capsys, tmp_path):
    code, out, err = run(capsys, "scene", "info", "foliage:0.02", "--accel", "cwbvh", "--accel", "bkd16",
                         "--two-level", "--vertex-layout", "indexed", "--json", str(tmp_path / "i.json"))
    assert code == 0, err
    info = json.loads((tmp_path / "i.json").read_text())
    assert list(info["accels"]) == ["cwbvh2", "bkd162"]
    for rec in info["accels"].values():
        assert rec["params"]["two_level"] and rec["params"]["vertex_layout"] == "indexed"
    assert "40 instances of shared bottom trees" in out


@pytest.mark.parametrize("args, words", [
    (["--accel", "octree"], ["octree", "bkd16", "cwbvh"]),
    (["--accel", "cwbvh", "--leaf-size", "4"], ["max_leaf_size", "1 to 3", "got 4"]),
    (["--accel", "bvh4", "--leaf-size", "17"], ["max_leaf_size", "1 to 16", "17"]),
    (["--accel", "bvh4", "--two-level"], ["tiny", "2 or more instances"]),
    (["--accel", "bkd2", "--two-level"], ["bkd2", "two-level already"]),
])
def test_bad_structure_options(capsys, args, words):
    code, _, err = run(capsys, "scene", "info", "tiny", *args)
    if "octree" in args:  # click's own choice check: one line too, exit status 2
        assert code == 2 and all(w in err for w in words)
        return
    line = one_line_error(code, err)
    assert all(w in line for w in words), line


def test_unknown_scene(capsys):
    code, _, err = run(capsys, "scene", "info", "no_such_scene_xyz")
    line = one_line_error(code, err)
    assert "no_such_scene_xyz" in line and "room" in line


def test_trace_roundtrip(capsys, tmp_path):
    rng = np.random.default_rng(0)
    rays = np.zeros((1000, 8), np.float32)
    rays[:, 0:3] = rng.uniform(-0.5, 0.5, (1000, 3))
    d = rng.normal(size=(1000, 3))
    rays[:, 4:7] = d / np.linalg.norm(d, axis=1, keepdims=True)
    rays[:, 7] = np.inf
    np.save(tmp_path / "rays.npy", rays)
    out = tmp_path / "hits.npz"
    js = tmp_path / "t.json"
    code, _, err = run(capsys, "trace", "--scene", "cube", "--accel", "cwbvh", "--vertex-layout", "indexed",
                       "--rays", str(tmp_path / "rays.npy"), "--out", str(out), "--json", str(js))
    assert code == 0, err
    with np.load(out) as z:
        assert z["t"].dtype == np.float32 and z["prim"].dtype == np.int32
        assert (z["prim"] >= 0).all()  # every ray starts inside the closed cube
        assert np.isfinite(z["t"]).all()
    report = json.loads(js.read_text())
    assert report["rays"] == 1000 and report["trace_s"] > 0 and report["mrays_per_s"] > 0
    assert report["accel"] == "cwbvh" and report["vertex_layout"] == "indexed"
    assert {"build_s", "device"} <= report.keys()


@pytest.mark.parametrize("content, message", [
    (lambda r: r[:, :6], "shape"),
    (lambda r: r.astype(np.float64), "float32"),
    (lambda r: np.where(np.arange(8) == 4, np.nan, r).astype(np.float32), "NaN"),
])
def test_trace_bad_rays(capsys, tmp_path, content, message):
    rays = np.tile(np.array([[0, 0, 0, 0, 1, 0, 0, np.inf]], np.float32), (4, 1))
    np.save(tmp_path / "rays.npy", content(rays))
    code, _, err = run(capsys, "trace", "--scene", "cube", "--rays", str(tmp_path / "rays.npy"),
                       "--out", str(tmp_path / "h.npz"))
    line = one_line_error(code, err)
    assert "rays.npy" in line and message in line


def test_trace_unreadable_rays(capsys, tmp_path):
    (tmp_path / "rays.npy").write_text("not an array")
    code, _, err = run(capsys, "trace", "--scene", "cube", "--rays", str(tmp_path / "rays.npy"),
                       "--out", str(tmp_path / "h.npz"))
    assert "rays.npy" in one_line_error(code, err)


def test_render_png_and_exr_deterministic(capsys, tmp_path):
    paths = []
    for name in ("a.exr", "b.exr"):
        code, _, err = run(capsys, "render", "--scene", "tiny", "--spp", "4", "--width", "32", "--height", "24",
                           "--seed", "5", "--out", str(tmp_path / name))
        assert code == 0, err
        paths.append(tmp_path / name)
    a, b = (read_image(p) for p in paths)
    assert a.shape == (24, 32)
    np.testing.assert_array_equal(a, b)
    assert 0 < a.max() <= 1 and a.min() >= 0
    code, _, _ = run(capsys, "render", "--scene", "tiny", "--spp", "4", "--width", "32", "--height", "24",
                     "--seed", "6", "--out", str(tmp_path / "c.exr"))
    assert not np.array_equal(read_image(tmp_path / "c.exr"), a)
    code, _, err = run(capsys, "render", "--scene", "tiny", "--spp", "2", "--width", "16", "--height", "16",
                       "--out", str(tmp_path / "d.png"))
    assert code == 0 and read_image(tmp_path / "d.png").shape == (16, 16)


def test_image_files_round_trip(tmp_path):
    from rtecl.imagefile import write_image

    img = np.random.default_rng(1).random((5, 7)).astype(np.float32)
    write_image(tmp_path / "x.exr", img)
    np.testing.assert_array_equal(read_image(tmp_path / "x.exr"), img)
    write_image(tmp_path / "x.png", img)
    png = read_image(tmp_path / "x.png")  # sRGB-encoded 8 bit, decoded to [0, 1]
    linear = np.where(png <= 0.04045, png / 12.92, ((png + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(linear, img, atol=0.01)


def test_render_bad_output(capsys, tmp_path):
    code, _, err = run(capsys, "render", "--scene", "tiny", "--spp", "1", "--width", "8", "--height", "8",
                       "--out", str(tmp_path / "x.gif2"))
    assert "x.gif2" in one_line_error(code, err)


@pytest.mark.parametrize("text", ["v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "", "v 0 0 0\nv 1 0 0\nf 1 2 9\n"])
def test_bad_mesh_file(capsys, tmp_path, text):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    code, _, err = run(capsys, "scene", "info", str(path))
    assert "bad.obj" in one_line_error(code, err)


SIM_KEYS = {
    "scene", "triangles", "accel", "shader", "l2", "treelets", "width", "height", "spp", "rays",
    "cycles", "clock_ghz", "throughput_mrays", "l1_hit_vertices", "l1_hit_nodes",
    "l1_bw_vertices_gbs", "l1_bw_nodes_gbs", "l2_hit_vertices", "l2_hit_nodes",
    "l2_bw_vertices_gbs", "l2_bw_nodes_gbs", "ray_bw_gbs", "mem_bw_gbs", "latency_cycles",
    "queue_switches", "avg_queue_size", "host_s", "sim_rays_per_host_s", "sim_cycles_per_host_s",
    "config", "counters",
}


@pytest.mark.parametrize("shader, l2", [("tail", "--l2"), ("continuation", "--no-l2")])
def test_simulate_json_and_image(capsys, tmp_path, shader, l2):
    js, img = tmp_path / "s.json", tmp_path / "s.png"
    code, out, err = run(capsys, "simulate", "--scene", "tiny", "--shader", shader, l2, "--spp", "2",
                         "--width", "12", "--height", "8", "--json", str(js), "--image", str(img),
                         "--l1-kb", "8", "--threads", "16")
    assert code == 0, err
    assert "L1 hit rate nodes" in out and "throughput" in out
    rec = json.loads(js.read_text())
    assert SIM_KEYS <= rec.keys()
    assert rec["shader"] == shader and rec["l2"] == (l2 == "--l2") and rec["treelets"] is False
    assert rec["config"]["l1_node_kb"] == rec["config"]["l1_vertex_kb"] == 8
    assert rec["config"]["threads"] == 16
    assert (rec["l2_hit_nodes"] is None) == (l2 == "--no-l2")
    assert rec["queue_switches"] is None and rec["avg_queue_size"] is None
    assert rec["rays"] == rec["counters"]["rays_finished"] > 12 * 8
    assert read_image(img).shape == (8, 12)


def test_simulate_config_file_and_bad_combinations(capsys, tmp_path):
    cfg = tmp_path / "e.toml"
    cfg.write_text("[engine]\nthreads = 8\nmem_latency = 300\n")
    js = tmp_path / "s.json"
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--spp", "1", "--width", "4", "--height", "4",
                       "--config", str(cfg), "--mem-latency", "200", "--json", str(js))
    assert code == 0, err
    conf = json.loads(js.read_text())["config"]
    assert conf["threads"] == 8 and conf["mem_latency"] == 200  # the command line wins
    for args, names in [(["--l1-line", "24"], "24"), (["--threads", "0"], "threads"),
                        (["--l2", "--l2-kb", "1", "--l1-line", "128"], "l2_line")]:
        code, _, err = run(capsys, "simulate", "--scene", "tiny", *args)
        assert names in one_line_error(code, err)
    cfg.write_text("thread = 8\n")
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--config", str(cfg))
    line = one_line_error(code, err)
    assert "e.toml" in line and "thread" in line
