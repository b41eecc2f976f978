"""``rtecl reproduce --study formats``: its runs, the keys the other studies' runs keep, and its
tables and plots, on a real ``--quick`` campaign and on hand-made records of every format."""

import dataclasses
import hashlib
import json
import math

import numpy as np

from rtecl.accel import BuildParams
from rtecl.camera import camera_for
from rtecl.study.campaign import plan
from rtecl.study.runs import QUICK_SIZE, STUDIES, Run, design_runs, formats_runs
from rtecl.catalog import load_scene
from rtecl.engine import EngineConfig
from rtecl.study.formats import format_format_tables, write_format_plots
from rtecl.host.ao import AOParams
from test_cli import run

STRUCTURES = ("bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh")
LAYOUTS = ("copies", "indexed")
SETUPS = [(l2, tl) for l2 in (False, True) for tl in (False, True)]
PNG = b"\x89PNG\r\n\x1a\n"


def _setup(l2, tl):
    return f"L2 {'on' if l2 else 'off'}, treelets {'on' if tl else 'off'}"


def _table(md, scene, title):
    """The markdown table under ``### title...`` of ``## scene``: {row: {column: cell}}."""
    section = md.split(f"\n## {scene}\n")[1].split("\n## ")[0]
    block = section.split(f"\n### {title}")[1].split("\n### ")[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in block.splitlines()
            if line.startswith("|")]
    head = rows[0][1:]
    return {r[0]: dict(zip(head, r[1:])) for r in rows[2:]}


def test_formats_runs_are_every_structure_layout_and_setup_once():
    runs = formats_runs("tiny")
    combos = {(r.accel, r.vertex_layout, dict(r.options)["l2"], dict(r.options)["treelets"]) for r in runs}
    assert len(runs) == 48 and combos == {(a, v, l2, tl) for a in STRUCTURES for v in LAYOUTS for l2, tl in SETUPS}
    assert all(r.shader == "tail" and r.scene == "tiny" for r in runs)
    sc = load_scene("tiny")
    assert len({plan(r, sc, True, 2, None).key for r in runs}) == 48
    assert len({r.label for r in runs}) == 48
    assert {r.label for r in runs if r.accel == "bkd16" and r.vertex_layout == "indexed"} == {
        f"bkd16 indexed vertices tail L2 {l2} treelets {tl}" for l2 in ("off", "on") for tl in ("off", "on")}


def test_a_copies_run_keeps_the_key_and_label_it_had_before_runs_named_a_layout():
    sc = load_scene("tiny")
    cam = dataclasses.replace(camera_for(sc), width=QUICK_SIZE[0], height=QUICK_SIZE[1])
    r = Run("tiny", "cbvh", "tail", (("l2", True), ("treelets", True)))
    # run_inputs as it was: the builders' default parameters whatever the run.
    before = {"scene_hash": sc.digest(), "accel": "cbvh", "build": dataclasses.asdict(BuildParams()),
              "shader": "tail", "camera": dataclasses.asdict(cam), "ao": dataclasses.asdict(AOParams(spp=2)),
              "engine": EngineConfig(l2=True, treelets=True).as_dict()}
    key = hashlib.sha256(json.dumps(before, sort_keys=True).encode()).hexdigest()[:24]
    assert plan(r, sc, True, 2, None).key == key
    assert r.label == "cbvh tail L2 on treelets on"
    indexed = dataclasses.replace(r, vertex_layout="indexed")
    assert plan(indexed, sc, True, 2, None).key != key
    # The design study's tail runs (one cycle per node test) are formats runs too: one record
    # serves both.
    design = {plan(x, sc, True, 2, None).key for x in design_runs("tiny")}
    shared = {(x.accel, x.vertex_layout, *(v for _, v in x.options)) for x in formats_runs("tiny")
              if plan(x, sc, True, 2, None).key in design}
    assert shared == {("bkd", "copies", l2, tl) for l2, tl in SETUPS} | {
        (a, "copies", l2, True) for a in ("nbvh", "cbvh") for l2 in (False, True)}


def test_quick_formats_campaign_tables_are_the_records_counters(capsys, tmp_path, monkeypatch):
    # Half the study (the whole one takes about a minute here, most of it compiling each kernel
    # configuration once): every structure and vertex layout, with L2 and treelets both off and
    # both on.
    keep = [r for r in formats_runs("x") if dict(r.options)["l2"] == dict(r.options)["treelets"]]
    monkeypatch.setitem(STUDIES, "formats", lambda scene: [dataclasses.replace(r, scene=scene) for r in keep])
    code, out, err = run(capsys, "reproduce", "--study", "formats", "--scenes", "foliage:0.02", "--quick",
                         "--spp", "2", "--jobs", "1", "--out", str(tmp_path))
    assert code == 0, err
    recs = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert len(recs) == 24 and all(r["status"] == "ok" for r in recs)
    # Each record says the layout its run asked for.
    assert all(("indexed vertices" in r["label"]) == (r["vertex_layout"] == "indexed") for r in recs)
    md = (tmp_path / "tables.md").read_text()
    nodes = _table(md, "foliage", "node bytes per ray")
    vertices = _table(md, "foliage", "vertex bytes per ray")
    l2 = _table(md, "foliage", "L2 hit rate")
    assert list(nodes) == [f"{a} {v}" for a in STRUCTURES for v in LAYOUTS]
    for r in recs:
        c, row, col = r["counters"], f"{r['accel']} {r['vertex_layout']}", _setup(r["l2"], r["treelets"])
        rays = c["rays_submitted"]  # every ray the shader stored finished once
        assert rays > 0
        # Printed to 0.1 B: within half of that of the counters' quotient.
        assert math.isclose(float(nodes[row][col]), c["l1_node_bytes"] / rays, abs_tol=0.05 + 1e-9)
        assert math.isclose(float(vertices[row][col]), c["l1_vertex_bytes"] / rays, abs_tol=0.05 + 1e-9)
        hits = c["l2_node_hit"], c["l2_node_access"], c["l2_vertex_hit"], c["l2_vertex_access"]
        assert l2[row][col] == (f"{100 * hits[0] / hits[1]:.1f} / {100 * hits[2] / hits[3]:.1f}" if r["l2"] else "-")
    for name in ("formats_bytes.png", "formats_hit_rates.png", "formats_memory.png", "formats_throughput.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG


def _record(scene, accel, layout, l2, tl, k):
    """A hand-made record: node bytes 100 k + 10 per ray over 100 rays, vertex bytes 7 k + 1,
    throughput k + 1 (k numbers the record)."""
    rec = {"scene": scene, "accel": accel, "vertex_layout": layout, "l2": l2, "treelets": tl, "triangles": 1000,
           "width": 32, "height": 32, "spp": 2, "device": "hand", "rays": 100, "fill_bytes": 250 * k,
           "counters": {"rays_finished": 100, "l1_node_bytes": 100 * (100 * k + 10), "l1_vertex_bytes": 100 * (7 * k + 1),
                        "mem_line_bytes": 200 * k, "stack_spill_bytes": 50 * k},
           "l1_hit_nodes": 50.0 + k / 10, "l1_hit_vertices": 40.0, "l2_hit_nodes": 90.0 if l2 else None,
           "l2_hit_vertices": 80.0 if l2 else None, "mem_bw_gbs": 3.0, "fill_bw_gbs": 1.0, "throughput_mrays": k + 1.0}
    if layout == "copies" and k % 2:
        del rec["vertex_layout"]  # a record written before records named their layout
    return rec


def test_tables_and_plots_of_every_format_on_hand_made_records(tmp_path):
    recs, k = [], 0
    for scene in ("a", "b"):
        for accel in reversed(STRUCTURES):  # the tables put them in the study's order
            for layout in LAYOUTS:
                for l2, tl in SETUPS:
                    if scene == "b" and accel == "cwbvh" and tl:
                        continue  # a run that has not finished: its cells are "-"
                    recs.append(_record(scene, accel, layout, l2, tl, k))
                    k += 1
    recs[0]["stale"] = True
    md = format_format_tables(recs)
    by = {(r["scene"], r["accel"], r.get("vertex_layout", "copies"), r["l2"], r["treelets"]): r for r in recs}
    for scene in ("a", "b"):
        nodes, tput = _table(md, scene, "node bytes per ray"), _table(md, scene, "throughput")
        assert list(nodes) == [f"{a} {v}" for a in STRUCTURES for v in LAYOUTS]
        l2 = _table(md, scene, "L2 hit rate")
        for a in STRUCTURES:
            for v in LAYOUTS:
                for l2_on, tl in SETUPS:
                    r, col = by.get((scene, a, v, l2_on, tl)), _setup(l2_on, tl)
                    if r is None:
                        assert nodes[f"{a} {v}"][col] == "-"
                        continue
                    k = r["throughput_mrays"] - 1
                    assert nodes[f"{a} {v}"][col].rstrip(" †") == f"{100 * k + 10:.1f}"
                    assert l2[f"{a} {v}"][col].rstrip(" †") == ("90.0 / 80.0" if l2_on else "-")
                    base = by[(scene, "bkd", "copies", l2_on, tl)]["throughput_mrays"]
                    assert tput[f"{a} {v}"][col].rstrip(" †") == f"{k + 1:.1f} ({(k + 1) / base:.2f}x)"
    assert _table(md, "a", "vertex bytes per ray")["cwbvh copies"]["L2 off, treelets off"] == "1.0 †"
    paths = write_format_plots(recs, tmp_path)
    assert [p.name for p in paths] == ["formats_bytes.png", "formats_hit_rates.png", "formats_memory.png",
                                       "formats_throughput.png"]
    assert all(p.read_bytes()[:8] == PNG for p in paths)


def test_the_formats_heat_maps_share_one_scale(tmp_path):
    from rtecl.heatmap import read_heatmap_scale
    from rtecl.study.formats import write_format_heatmaps

    records = []
    for i, accel in enumerate(("bkd", "bvh4", "cwbvh")):
        values = np.full((6, 8), 10.0 * (i + 1), np.float32)
        values[0, 0] = 0
        np.save(tmp_path / f"{accel}.npy", values)
        for l2, tl in ((False, False), (True, False)):
            records.append({"scene": "room", "accel": accel, "vertex_layout": "copies", "l2": l2, "treelets": tl,
                            **({"heatmap": str(tmp_path / f"{accel}.npy")} if not l2 else {})})
    paths = write_format_heatmaps(records, tmp_path)
    assert [p.name for p in paths] == [f"heat_nodes_room_copies_{a}.png" for a in ("bkd", "bvh4", "cwbvh")]
    assert {(read_heatmap_scale(p)["scale_min"], read_heatmap_scale(p)["scale_max"]) for p in paths} == {(0.0, 30.0)}


def test_a_cell_shows_its_seed_to_seed_spread():
    from rtecl.study.spread import figure_spread

    rec = {"x": 2.0, "seeds": {"seeds": [0, 1], "figures": {"x": {"values": [1.0, 3.0], "sd": 1.4142}}}}
    assert figure_spread(rec, "x", "{:.1f}") == " ±1.4"
    assert figure_spread({"x": 2.0}, "x", "{:.1f}") == ""
