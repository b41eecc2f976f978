"""benchmarks/kernel_profile.py's reading of cachegrind's output: each kernel line's counts, the
PoCL copy of the main source one line below the original, nothing from outside the kernels; and
benchmarks/intel_profile.py's mapping of perf's samples through the kernel's line table."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_tool(name="kernel_profile"):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_counts_per_kernel_line(tmp_path):
    tool = load_tool()
    cache = ROOT / "kernels" / "engine_cache.h"
    out = tmp_path / "cachegrind.out"
    out.write_text("\n".join([
        "desc: I1 cache: 32768 B, 64 B, 8-way associative",
        "cmd: python",
        "events: Ir I1mr ILmr Dr D1mr DLmr Dw D1mw DLmw Bc Bcm Bi Bim",
        "fl=.cache/pocl/kcache/tempfile_AbCdEf.cl",  # PoCL's copy, wherever its cache is
        "fn=_pocl_kernel_engine_run",
        "0 7 0 0 0 0 0 0 0 0 0 0 0 0",
        "101 50 0 0 10 3 2 5 1 1 4 2 0 0",
        f"fl={cache}",
        "fn=_pocl_kernel_engine_run",
        "39 20 0 0 5 4 0 0 0 0 0 0 0 0",
        "39 1 0 0 1 1 1 0 0 0 1 1 0 0",
        "fl=python3.11/ceval.c",
        "fn=_PyEval_EvalFrameDefault",
        "39 1000 0 0 100 90 0 0 0 0 9 9 0 0",
    ]) + "\n")
    ir, d1, bcm, last = tool.kernel_lines(out)
    assert dict(ir) == {("engine.cl", 0): 7, ("engine.cl", 100): 50, ("engine_cache.h", 39): 21}
    assert d1[("engine.cl", 100)] == 3 and d1[("engine_cache.h", 39)] == 5
    assert bcm[("engine.cl", 100)] == 2 and bcm[("engine_cache.h", 39)] == 1
    assert last[("engine.cl", 100)] == 3 and last[("engine_cache.h", 39)] == 1 and not last[("engine.cl", 0)]
    assert tool.source_line("engine_cache.h", 39) == cache.read_text().splitlines()[38].strip()[:80]


def test_samples_per_kernel_line():
    tool = load_tool("intel_profile")
    decoded = "\n".join([
        "Contents of the .debug_line section:",
        "engine_cache.h:",
        "File name                            Line number    Starting address    View    Stmt",
        "./1:[++]",
        "1                                            119                   0               x",
        "1                                              0               0x187",
        f"{ROOT / 'kernels' / 'engine_threads.h'}:",
        "engine_threads.h                              59               0x22c               x",
        "engine_threads.h                              60               0x240               x",
    ])
    table = tool.line_table(decoded)
    assert table == [(0, ("engine.cl", 119)), (0x187, ("engine.cl", 0)), (0x22c, ("engine_threads.h", 59)),
                     (0x240, ("engine_threads.h", 60))]
    base = 0x7F0000001000
    ips = [base, base + 0x186, base + 0x187, base + 0x230, base + 0x240, base + 0x2FF, base + 0x300, 0x400000]
    lines, total = tool.attribute(ips, base, 0x300, table)
    # Outside the kernel's code (past its end, another library) counts in the total only.
    assert total == 8
    assert dict(lines) == {("engine.cl", 119): 2, ("engine.cl", 0): 1, ("engine_threads.h", 59): 1,
                           ("engine_threads.h", 60): 2}


def test_trace_kernel_lines():
    """The functional kernel's table (``--trace``) names its main source by another number; a
    header's rows keep the header's name."""
    tool = load_tool("intel_profile")
    decoded = "\n".join([
        "./2:[++]",
        "2                                             78               0x40               x",
        f"{ROOT / 'kernels' / 'bvh4.h'}:",
        "bvh4.h                                        24               0x80               x",
    ])
    assert tool.line_table(decoded, "trace.cl") == [(0x40, ("trace.cl", 78)), (0x80, ("bvh4.h", 24))]
