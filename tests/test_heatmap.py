"""Heat maps: a render's per-pixel work counts, the heat map file and its scale, ``rtecl render
--heatmap``."""

import dataclasses

import matplotlib
import numpy as np
import OpenImageIO as oiio
import pytest

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.catalog import load_scene
from test_cli import run
from rtecl.errors import InputError
from rtecl.heatmap import COLORMAP, MARGIN, MIN_LONG_SIDE, check_heatmap_path, read_heatmap_scale, write_heatmap
from rtecl.host.ao import AOParams, ao_rays
from rtecl.imagefile import read_image, write_image
from rtecl.reference import brute_force
from rtecl.render import render_ao
from rtecl.trace import Tracer




def one_line_error(code, err):
    assert code == 2
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("rtecl: error:"), err
    return lines[0]


def _frame(width=32, height=24):
    sc = load_scene("tiny")
    return sc, dataclasses.replace(camera_for(sc), width=width, height=height)


def _rgb(path):
    inp = oiio.ImageInput.open(str(path))
    try:
        return np.asarray(inp.read_image("uint8"))
    finally:
        inp.close()


@pytest.mark.parametrize("accel", ["bkd", "nbvh"])
def test_work_counts_are_each_pixels_rays_summed(rt, accel):
    sc, cam = _frame()
    ao = AOParams(spp=4, seed=3)
    tracer = Tracer(build(sc, accel), rt)
    r = render_ao(sc, tracer, cam, ao)
    assert r.nodes.shape == r.tris.shape == (24, 32) and r.nodes.dtype == r.tris.dtype == np.int64
    # The same rays traced here, their counts added up by owner with np.add.at.
    primary = cam.rays()
    first = tracer.trace(primary)
    rays, owner = ao_rays(sc, primary, first.t, first.prim, np.arange(len(primary)), ao)
    occl = tracer.trace(rays, any_hit=True)
    assert r.primary_rays + r.ao_rays == len(primary) + len(rays)
    for field in ("nodes", "tris"):
        want = getattr(first, field).astype(np.int64)
        np.add.at(want, owner, getattr(occl, field).astype(np.int64))
        np.testing.assert_array_equal(getattr(r, field).ravel(), want)
        assert getattr(r, field).sum() == getattr(first, field).sum(dtype=np.int64) + \
            getattr(occl, field).sum(dtype=np.int64)
    # Brute force: every ray that hits tested that triangle at least, and a ray that hits
    # entered the root node; a pixel whose primary ray misses spawns no AO ray.
    hit = brute_force(sc, primary)[1] >= 0
    occluded = np.bincount(owner[brute_force(sc, rays, any_hit=True)[1] >= 0], minlength=len(primary))
    assert hit.any() and not hit.all() and occluded.any()
    assert np.all(r.tris.ravel() >= hit + occluded) and np.all(r.nodes.ravel()[hit] >= 1 + ao.spp)
    np.testing.assert_array_equal(r.nodes.ravel()[~hit], first.nodes[~hit])


def test_heatmap_png_is_the_false_colour_frame_with_its_scale(tmp_path):
    values = np.random.default_rng(2).integers(0, 500, (24, 32)).astype(np.int64)
    values[3, 4] = 0
    assert write_heatmap(tmp_path / "h.png", values, "nodes", "node visits", title="t") == (0.0, values.max())
    meta = read_heatmap_scale(tmp_path / "h.png")
    assert meta["scale_min"] == 0.0 and meta["scale_max"] == float(values.max())
    assert (meta["quantity"], meta["unit"], meta["colormap"]) == ("nodes", "node visits", COLORMAP)
    assert "32x24" in meta["description"] and meta["description"].startswith("t: ")
    # Each frame pixel is one square block of its colour, none interpolated.
    png = _rgb(tmp_path / "h.png")
    z = -(-MIN_LONG_SIDE // 32)
    top = MARGIN + 30  # the title's room
    blocks = png[top : top + 24 * z, MARGIN : MARGIN + 32 * z].reshape(24, z, 32, z, 3)
    assert (blocks == blocks[:, :1, :, :1]).all()
    want = matplotlib.colormaps[COLORMAP](values / values.max(), bytes=True)[..., :3]
    np.testing.assert_array_equal(blocks[:, 0, :, 0], want)
    assert png.shape[1] > 32 * z + 2 * MARGIN  # room for the colour bar


def test_heatmap_explicit_scale_exr_and_all_zero(tmp_path):
    values = np.arange(12, dtype=np.float64).reshape(3, 4) * 7
    assert write_heatmap(tmp_path / "s.png", values, "tris", "triangle tests", scale=(10, 40)) == (10.0, 40.0)
    meta = read_heatmap_scale(tmp_path / "s.png")
    assert (meta["scale_min"], meta["scale_max"]) == (10.0, 40.0)
    z = -(-MIN_LONG_SIDE // 4)
    blocks = _rgb(tmp_path / "s.png")[MARGIN : MARGIN + 3 * z : z, MARGIN : MARGIN + 4 * z : z]
    want = matplotlib.colormaps[COLORMAP](np.clip((values - 10) / 30, 0, 1), bytes=True)[..., :3]
    np.testing.assert_array_equal(blocks, want)
    # EXR: the values themselves, with the same metadata.
    write_heatmap(tmp_path / "s.exr", values, "tris", "triangle tests")
    np.testing.assert_array_equal(read_image(tmp_path / "s.exr"), values)
    meta = read_heatmap_scale(tmp_path / "s.exr")
    assert (meta["quantity"], meta["scale_min"], meta["scale_max"]) == ("tris", 0.0, 77.0)
    assert write_heatmap(tmp_path / "z.png", np.zeros((2, 2)), "nodes", "node visits") == (0.0, 1.0)
    for bad in ((5, 5), (1, float("nan"))):
        with pytest.raises(InputError, match="scale"):
            write_heatmap(tmp_path / "b.png", values, "nodes", "node visits", scale=bad)
    write_image(tmp_path / "plain.png", np.zeros((2, 2), np.float32))
    with pytest.raises(InputError, match="holds no rtecl heat map"):
        read_heatmap_scale(tmp_path / "plain.png")


@pytest.mark.parametrize("name, expect", [("missing/x.png", "folder"), ("x.jpg", "expected .png"),
                                          ("x.gif", "unsupported image type")])
def test_check_heatmap_path(tmp_path, name, expect):
    with pytest.raises(InputError, match=expect) as e:
        check_heatmap_path(tmp_path / name, "--heatmap")
    assert str(e.value).startswith(f"--heatmap {tmp_path / name}") and "\n" not in str(e.value)


def test_render_heatmap_bad_input_is_refused_before_any_work(capsys, tmp_path, monkeypatch):
    def no_work(*_):
        raise AssertionError("the scene was loaded")

    monkeypatch.setattr("rtecl.catalog.load_scene", no_work)
    out = tmp_path / "ao.png"
    code, _, err = run(capsys, "render", "--scene", "tiny", "--out", str(out),
                       "--heatmap", str(tmp_path / "missing_dir" / "x.png"))
    line = one_line_error(code, err)
    assert "--heatmap" in line and "missing_dir" in line and "does not exist" in line
    code, _, err = run(capsys, "render", "--scene", "tiny", "--out", str(out), "--heatmap-of", "triangles")
    assert "--heatmap-of triangles" in one_line_error(code, err)
    code, _, err = run(capsys, "render", "--scene", "tiny", "--out", str(out), "--heatmap", str(out))
    assert "same file as --out" in one_line_error(code, err)
    assert list(tmp_path.iterdir()) == []


def test_render_writes_the_heatmap(capsys, tmp_path, rt):
    code, out, err = run(capsys, "render", "--scene", "tiny", "--width", "32", "--height", "24", "--spp", "2",
                         "--out", str(tmp_path / "ao.png"), "--heatmap", str(tmp_path / "h.png"),
                         "--heatmap-of", "triangles")
    assert code == 0, err
    sc, cam = _frame()
    tris = render_ao(sc, Tracer(build(sc, "bkd"), rt), cam, AOParams(spp=2)).tris
    meta = read_heatmap_scale(tmp_path / "h.png")
    assert (meta["quantity"], meta["unit"]) == ("triangles", "triangle tests")
    assert (meta["scale_min"], meta["scale_max"]) == (0.0, float(tris.max()))
    assert f"scale 0 to {tris.max()}; {tris.sum():,} in all, {tris.mean():.1f} a pixel" in out
    assert read_image(tmp_path / "ao.png").shape == (24, 32)
