"""The command line: every command runs, bad input gives one line and exit status 2."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from rtecl.camera import camera_for
from rtecl.catalog import load_scene
from rtecl.cli import main
from rtecl.imagefile import read_image
from rtecl.reference import brute_force


def run(capsys, *args):
    try:
        main(list(args))
        code = 0
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def primary_hits(scene, width, height):
    """Pixels of ``scene``'s camera at width x height whose primary ray hits (brute force)."""
    rays = dataclasses.replace(camera_for(scene), width=width, height=height).rays()
    return brute_force(scene, rays)[1] >= 0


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
    code, _, err = run(capsys, "render", "--scene", "tiny", "--device", "no-such-gpu", "--out", "x.png")
    assert "no-such-gpu" in one_line_error(code, err)
    code, _, err = run(capsys, "render", "--scene", "tiny", "--device", "99", "--out", "x.png")
    assert "99" in one_line_error(code, err)


def test_scene_info(capsys, tmp_path):
    code, out, _ = run(capsys, "scene", "info", "tiny", "--json", str(tmp_path / "i.json"))
    assert code == 0
    info = json.loads((tmp_path / "i.json").read_text())
    accels = info["accels"]
    # Every structure; no two-level ones, as tiny shares no mesh.
    assert list(accels) == ["bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh"]
    for accel in accels:
        assert f"\n{accel:6} " in out
    # 26 triangles (worked out in test_scenes), a B-KD leaf each; binary trees: the node BVH
    # has 2 x leaves - 1 nodes, the child BVH (no leaf nodes) leaves - 1.
    assert info["triangles"] == 26 and (accels["bkd"]["leaves"], accels["bkd"]["nodes"]) == (26, 25)
    assert (accels["bkd16"]["leaves"], accels["bkd16"]["nodes"]) == (26, 25)
    assert accels["bkd16"]["bytes"] < accels["bkd"]["bytes"]
    assert accels["nbvh"]["nodes"] == 2 * accels["nbvh"]["leaves"] - 1
    assert accels["cbvh"]["nodes"] == accels["cbvh"]["leaves"] - 1
    assert accels["cwbvh"]["params"]["max_leaf_size"] == 3
    # The whole node BVH (32 B nodes) fits one 32 kB treelet, whichever the cut.
    tree_bytes = 32 * accels["nbvh"]["nodes"]
    for method in ("cost", "greedy", "merged"):
        tl = accels["nbvh"]["treelets"][method]
        assert (tl["treelets"], tl["bytes_min"], tl["bytes_max"]) == (1, tree_bytes, tree_bytes)
        assert tl["mean_fill"] == pytest.approx(tree_bytes / 32768)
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
    t, prim, u, v = brute_force(load_scene("cube"), rays)
    assert (prim >= 0).all()  # every ray starts inside the closed cube
    with np.load(out) as z:
        assert z["t"].dtype == np.float32 and z["prim"].dtype == np.int32
        for name, want in (("t", t), ("prim", prim), ("u", u), ("v", v)):
            np.testing.assert_array_equal(z[name], want)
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


def test_render_png_and_exr_deterministic_ao_values(capsys, tmp_path):
    paths = []
    for name in ("a.exr", "b.exr"):
        code, out, err = run(capsys, "render", "--scene", "tiny", "--spp", "4", "--width", "32", "--height", "24",
                             "--seed", "5", "--out", str(tmp_path / name))
        assert code == 0, err
        paths.append(tmp_path / name)
    a, b = (read_image(p) for p in paths)
    assert a.shape == (24, 32)
    np.testing.assert_array_equal(a, b)
    # A pixel is black where its primary ray misses, else the fraction of its 4 AO rays that
    # escape; one primary ray per pixel and 4 AO rays per primary hit were traced.
    hit = primary_hits(load_scene("tiny"), 32, 24).reshape(24, 32)
    assert hit.any() and not hit.all()
    assert np.all(a[~hit] == 0) and np.all(np.isin(a[hit], [0, 0.25, 0.5, 0.75, 1]))
    assert f"{32 * 24 + 4 * int(hit.sum()):,} rays in" in out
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
    "ray_bytes", "ray_gb_per_frame", "fill_bw_gbs", "crossings_per_ray", "rays_in_flight_mean",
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
    # Where it ran: the device's platform and versions, the host CPU, this checkout's commit.
    import subprocess

    import rtecl
    from rtecl.device import runtime
    from rtecl.opencl.cpu import host_cpu

    dev, prov = runtime(None).device, rec["provenance"]
    assert (prov["platform"], prov["device"], prov["driver_version"]) == (
        dev.platform.name.strip(), dev.name.strip(), dev.driver_version.strip())
    assert prov["platform_version"] == dev.platform.version.strip() and prov["cpu"] == host_cpu().short()
    checkout = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True)
    if Path(rtecl.__file__).resolve().parent == checkout / "rtecl":  # an editable install of this checkout
        assert prov["commit"] == (head.stdout.strip() if head.returncode == 0 else None)
    assert rec["queue_switches"] is None and rec["avg_queue_size"] is None
    # One primary ray per pixel and 2 AO rays per primary hit, whichever the shader.
    assert rec["rays"] == 12 * 8 + 2 * int(primary_hits(load_scene("tiny"), 12, 8).sum())
    assert read_image(img).shape == (8, 12)


def test_simulate_treelet_options(capsys, tmp_path):
    js = tmp_path / "t.json"
    code, out, err = run(capsys, "simulate", "--scene", "room:0.02", "--spp", "2", "--width", "12",
                         "--height", "8", "--treelets", "--treelet-kb", "1", "--treelet-partition", "merged",
                         "--treelet-crossing", "defer", "--treelet-charge", "0.1", "--queue-capacity", "64",
                         "--trav-planes-per-cycle", "4", "--json", str(js))
    assert code == 0, err
    assert "treelet crossings per ray" in out
    rec = json.loads(js.read_text())
    c = rec["config"]
    assert (c["treelet_partition"], c["treelet_crossing"], c["treelet_charge"], c["queue_capacity"],
            c["trav_planes_per_cycle"]) == ("merged", "defer", 0.1, 64, 4)
    tl = rec["treelet_summary"]
    assert tl["partition"] == "merged" and tl["budget_bytes"] == 1024 and 0 < tl["mean_fill"] <= 1
    # The defer crossing's per-ray stacks: 64 threads x 4 rays x 64 entries x 12 B.
    assert rec["defer_onchip_bytes"] == 64 * 4 * 64 * 12
    assert rec["crossings_per_ray"] > 0
    assert rec["record_bytes"]["treelet_entry"] == 12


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


def test_simulate_units_and_memory(capsys, tmp_path):
    js = tmp_path / "u.json"
    code, out, err = run(capsys, "simulate", "--scene", "room:0.02", "--spp", "2", "--width", "12", "--height", "8",
                         "--units", "2", "--mem-gbs", "100", "--mem-channels", "4", "--mem-row-bytes", "2048",
                         "--treelets", "--scheduler", "lazy-per-unit", "--io-cycles-per-thread", "2", "--json", str(js))
    assert code == 0, err
    assert "2 units" in out and "DRAM utilisation" in out and "memory latency mean / p99" in out
    rec = json.loads(js.read_text())
    assert rec["units"] == 2 and [u["unit"] for u in rec["units_detail"]] == [0, 1]
    assert 0 < rec["dram_utilisation"] < 1 and rec["mem_latency_p99"] >= rec["mem_latency_mean"] > 0
    c = rec["config"]
    assert (c["mem_gbs"], c["mem_channels"], c["mem_row_bytes"], c["scheduler"], c["io_cycles_per_thread"]) == (
        100.0, 4, 2048, "lazy-per-unit", 2)


@pytest.mark.parametrize("args, needles", [
    (["--units", "0"], ["--units", "0 is not in the range x>=1"]),
    (["--mem-gbs", "-3"], ["--mem-gbs", "x>=0"]),  # 0 is the default: unlimited bandwidth
    (["--scheduler", "busiest"], ["--scheduler", "'lazy', 'lazy-per-unit', 'largest'"]),
    (["--mem-channels", "0"], ["--mem-channels", "x>=1"]),
])
def test_simulate_bad_units_and_memory_options(capsys, args, needles):
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--spp", "1", "--width", "4", "--height", "4", *args)
    assert code == 2 and len([l for l in err.splitlines() if l.strip()]) <= 3 and "Traceback" not in err
    for needle in needles:
        assert needle in err


def test_simulate_more_units_than_the_device_holds(capsys):
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--spp", "1", "--width", "4", "--height", "4",
                       "--units", "10000000")
    line = one_line_error(code, err)
    assert "--units 10000000: the units need" in line and "units fit" in line


def test_simulate_parts_is_marked_approximate(capsys, tmp_path):
    js = tmp_path / "p.json"
    code, out, err = run(capsys, "simulate", "--scene", "room:0.02", "--spp", "2", "--width", "16", "--height",
                         "12", "--parts", "2", "--json", str(js))
    assert code == 0, err
    assert "APPROXIMATE: 2 bands" in out
    rec = json.loads(js.read_text())
    approx = rec["approximate"]
    assert approx["method"] == "bands" and approx["parts"] == 2 and len(approx["bands"]) == 2
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--spp", "1", "--width", "4", "--height", "4",
                       "--parts", "5")
    assert "--parts 5: expected 1 to 4" in one_line_error(code, err)
