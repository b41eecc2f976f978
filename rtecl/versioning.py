"""The version of the model: what a simulated figure depends on besides its inputs.

A campaign's results carry it, so that a result computed by older code is never silently
reused (``rtecl reproduce --reuse-stale`` keeps such results on purpose and marks them).

It is the package version and a hash of every kernel source and every Python module of the
package except those that only present results (``PRESENTATION``): a new module counts as part
of the model until it is listed there, so forgetting to list one costs a re-run, never a stale
figure. Sources that move code without moving a figure (checked with the 72-run exactness dump,
``tests/exactness_dump.py``) keep the earlier version: ``EQUIVALENT`` names them, so that a
stored campaign does not go stale because files moved.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import rtecl

#: Modules (relative to the package's folders) that format, plot or orchestrate results without
#: changing a simulated figure; a name ending in / stands for every module below it.
PRESENTATION = frozenset({
    "rtecl/cli.py", "rtecl/cli_simulate.py", "rtecl/cli_common.py", "rtecl/config_options.py", "rtecl/study/",
    "rtecl/versioning.py", "rtecl/errors.py", "rtecl/heatmap.py",
    # Which runtime runs the kernels and what a record says of it (the build options, which do
    # change figures, live in rtecl/opencl/probe.py, part of the model).
    "rtecl/provenance.py", "rtecl/opencl/__init__.py", "rtecl/opencl/icd.py", "rtecl/opencl/cpu.py",
    # A preset only chooses a run's inputs, which its key (rtecl.study.campaign.run_inputs) and
    # its record hold in full.
    "rtecl/preset.py",
})


def presentation(name: str) -> bool:
    """Whether source ``name`` (``rtecl/study/design.py``) only presents results."""
    return name in PRESENTATION or any(name.startswith(p) for p in PRESENTATION if p.endswith("/"))


def _sources() -> list[tuple[str, Path]]:
    """(name, path) of every source that makes up the model, in a fixed order."""
    import rtecl.host
    import rtecl.kernels

    roots = {"rtecl": Path(rtecl.__file__).parent, "host": Path(rtecl.host.__file__).parent,
             "kernels": Path(rtecl.kernels.__file__).parent}
    out = []
    for prefix, root in roots.items():
        for path in sorted(root.rglob("*")):
            if path.suffix not in (".py", ".cl", ".h") or "__pycache__" in path.parts:
                continue
            name = f"{prefix}/{path.relative_to(root).as_posix()}"
            if prefix == "rtecl" and any(path.is_relative_to(roots[k]) for k in ("host", "kernels")):
                continue  # installed (not editable), host/ and kernels/ sit inside rtecl/: named once
            if not presentation(name):
                out.append((name, path))
    return out


#: Sources declared to compute every figure as an earlier version's did: their own version ->
#: (the version they keep, the commit that version is the sources of, why). Each entry rests on
#: the 72-run exactness dump coming out identical at both; any later change to a model source
#: makes a new version, as it must.
EQUIVALENT = {
    "0.1.0+b804c34be994": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "review mend of 16/16: the thread record's comment reflowed (rtecl/engine/records.py): every "
        "counter, cycle, channel's bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+ba7377499a4b": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "issue 16/16: the engine thread's fields reordered so that a traversal pass reads four of its "
        "64 B lines, where it read five (kernels/engine_layouts.h EngineThread, records.py ENGINE_THREAD): "
        "every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run dump identical, "
        "and the reference matrix without a difference"),
    "0.1.0+8a7225b9f095": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "final review of 16/16: wide_children's slot-order path, which no kernel called once the any-hit "
        "walk kept frames, removed (kernels/wide.h): every counter, cycle, channel's bytes, latency "
        "histogram and pixel of the 72-run dump identical"),
    "0.1.0+7e3241753819": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "review mend of 16/16: a stack overflow in the wide BVHs' any-hit walk counted in frames "
        "(rtecl/trace.py), the frames' measured gains in kernels/wide.h: every counter, cycle, channel's "
        "bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+89e3803d2768": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "issue 16/16: the functional any-hit walk of the wide BVHs keeps a frame per node (kernels/wide.h "
        "WideFrame), lane masks made by one multiply (lane_bits), the triangle test's comparisons joined "
        "bitwise: every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run dump "
        "identical"),
    "0.1.0+cd303a3b2a3b": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "review mend of 16/16: a comment on CacheWay (kernels/engine_layouts.h: its tag first, as cache_find4 "
        "reads a set): every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run dump "
        "identical"),
    "0.1.0+4d9c58558476": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "issue 16/16: a 4-way cache set read as one 32 B vector, its tags and ages its even and odd lanes "
        "(kernels/engine_cache.h cache_find4): every counter, cycle, channel's bytes, latency histogram and "
        "pixel of the 72-run dump identical"),
    "0.1.0+19cff97d6711": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "review mend of 16/16: one L1 lookup (kernels/engine_cache.h l1_find) for demand requests and "
        "prefetches, the fill cycles no longer reset (written at a miss before any read): every counter, "
        "cycle, channel's bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+51ade3cf325c": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "issue 16/16: a cache way is its tag and age, 8 B, its fill cycle kept beside it and read only "
        "while the tag marks the fill in flight (kernels/engine_cache.h INFLIGHT, records.py CACHE_FILL): "
        "every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run dump identical, "
        "and the reference matrix without a difference"),
    "0.1.0+b56316697bc2": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "review mend of 16/16: two comments corrected (a figure, a reference): every counter, cycle, "
        "channel's bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+43f61fbfdbfb": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "issue 16/16: a 4-way cache set looked up as uint4 vectors of its tags and ages, without a "
        "branch (kernels/engine_cache.h cache_find4): every counter, cycle, channel's bytes, latency "
        "histogram and pixel of the 72-run dump identical, and the reference matrix without a difference"),
    "0.1.0+e064d319485d": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "issue 16/16: the binary structures' steps (B-KD, node and child BVHs) clip a packet's rays as "
        "one vector (kernels/trav.h PacketLanes, ray.h SLAB_CLIP): every counter, cycle, channel's bytes, "
        "latency histogram and pixel of the 72-run dump identical, and the reference matrix without a "
        "difference"),
    "0.1.0+4a5cebc07ee7": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "review mend of 16/16: the thread record's size written as its 10 lines, a comment's figure "
        "corrected: every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run "
        "dump identical"),
    "0.1.0+2ac8a19b766d": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "issue 16/16: the event loop keeps each unit's first next event (kernels/engine.cl wake) and "
        "the thread record's fields are in the order the passes use them, 640 B (engine_layouts.h, "
        "records.py): every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run "
        "dump identical, and the reference matrix without a difference"),
    "0.1.0+698cf4ac7484": (
        "0.1.0+ac2e1cb4cb95", "e8cdbbc",
        "review mend of 16/16: the slab distance's fused multiply-add named once (kernels/ray.h SLAB_T, "
        "also in bvh4.h and cwbvh.h) and the IO unit's next event in one place (engine.cl io_event): "
        "every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+060e12444dd1": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 16/16 item 1: the engine's event loop runs only the units whose events are due and "
        "accounts each unit's idle cycles when it acts (kernels/engine.cl): every counter, cycle, "
        "channel's bytes, latency histogram and pixel of the 72-run dump identical, and the reference "
        "matrix's ten multi-unit configurations without a difference"),
    "0.1.0+a84b22df2c3c": (
        "0.1.0+7b31139e6d82", "130897a",
        "issues 10/16 (device choice, provenance, errors) and 11/16 (the house: modules moved and "
        "split, kernels reorganized): every counter, cycle, channel's bytes, latency histogram and "
        "pixel of the 72-run dump identical"),
    "0.1.0+89542c6c4856": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 15/16 items 2-6: the diffuse workload, sampled frames and seeds (new options, off by "
        "default), the per-ray costs of heat maps (kernels/engine_costs.h, compiled out unless asked) and "
        "the simulate command moved into rtecl.cli_simulate: every counter, cycle, channel's bytes, "
        "latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+04fc9a0340d5": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 15/16 review mend: a sampled frame's replicates estimate each frame once and reuse the first "
        "replicate's shader, and a lit diffuse frame keeps no escape counts: every counter, cycle, channel's "
        "bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+724bbf9e33f2": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 15/16 item 2: next-event rays to emitters in the diffuse workload (the room's lamps emit: "
        "Scene.emission, its geometry unchanged) and merged misses among the per-ray costs: every counter, "
        "cycle, channel's bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+c8d0f64b6e4f": (
        "0.1.0+eb4d24266476", "d10c372",
        "the reference model's geometry unit moved into rtecl.refmodel.geometry (under 600 lines a module), "
        "on top of 15/16's ray streams: every counter, cycle, channel's bytes, latency histogram and pixel "
        "of the 72-run dump identical"),
    "0.1.0+81d0beb28f99": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 15/16's ray streams (rtecl simulate --rays; host.shaders.RayStream), on top of 14/16: every "
        "counter, cycle, channel's bytes, latency histogram and pixel of the 72-run dump identical, the "
        "prefetch counters all 0"),
    "0.1.0+11312b1831fb": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 14/16: treelet prefetching (EngineConfig.treelet_prefetch, off by default) and the energy "
        "model (figures from counters, nothing simulated): every counter, cycle, channel's bytes, latency "
        "histogram and pixel of the 72-run dump identical, the new prefetch counters all 0"),
    "0.1.0+dfd7e5f69e4b": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 13/16's last variant: a B-KD leaf that costs a node fetch (EngineConfig.leaf_fetch, off "
        "by default; the leaf records' region is empty without it; a test suite case more): every counter, cycle, channel's "
        "bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+4bff2aff3cdd": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 13/16's review: an interleaved tail group's pixels clamped once, one spelling of an "
        "unbounded AO length (AOParams.length_from), on top of the interleaved packets and the shared "
        "TOML reader: every counter, cycle, channel's bytes, latency histogram and pixel of the 72-run "
        "dump identical"),
    "0.1.0+54d82db11661": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 13/16: the interleaved packet formation of tail shaders (AOParams.packets, off by "
        "default) and the TOML reader moved into rtecl.engine.config.read_toml: every counter, cycle, "
        "channel's bytes, latency histogram and pixel of the 72-run dump identical"),
    "0.1.0+1fabdbe23409": (
        "0.1.0+eb4d24266476", "d10c372",
        "issue 13/16: the TOML reading of an engine config moved into rtecl.engine.config.read_toml, "
        "shared with the fidelity study's sweep file: every counter, cycle, channel's bytes, latency "
        "histogram and pixel of the 72-run dump identical"),
}


def source_hash(named_sources) -> str:
    """``<package version>+<first 12 hex digits>`` of (name, bytes) pairs, in the order given."""
    h = hashlib.sha256()
    for name, data in named_sources:
        h.update(name.encode())
        h.update(b"\0")
        h.update(data)
        h.update(b"\0")
    return f"{rtecl.__version__}+{h.hexdigest()[:12]}"


@functools.cache
def source_version() -> str:
    """The version of this tree's model sources themselves (before ``EQUIVALENT``)."""
    return source_hash((name, path.read_bytes()) for name, path in _sources())


@functools.cache
def model_version() -> str:
    """The version records carry: ``source_version()``, or the earlier version its sources are
    declared equivalent to."""
    raw = source_version()
    return EQUIVALENT[raw][0] if raw in EQUIVALENT else raw
