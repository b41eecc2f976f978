"""benchmarks/kernel_profile.py's reading of cachegrind's output: each kernel line's counts, the
PoCL copy of the main source one line below the original, nothing from outside the kernels."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_tool():
    spec = importlib.util.spec_from_file_location("kernel_profile", ROOT / "benchmarks" / "kernel_profile.py")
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
        "fl=/root/.cache/pocl/kcache/tempfile_AbCdEf.cl",
        "fn=_pocl_kernel_engine_run",
        "0 7 0 0 0 0 0 0 0 0 0 0 0 0",
        "101 50 0 0 10 3 0 0 0 0 4 2 0 0",
        f"fl={cache}",
        "fn=_pocl_kernel_engine_run",
        "39 20 0 0 5 4 0 0 0 0 0 0 0 0",
        "39 1 0 0 1 1 0 0 0 0 1 1 0 0",
        "fl=/usr/lib/python3.11/ceval.c",
        "fn=_PyEval_EvalFrameDefault",
        "39 1000 0 0 100 90 0 0 0 0 9 9 0 0",
    ]) + "\n")
    ir, d1, bcm = tool.kernel_lines(out)
    assert dict(ir) == {("engine.cl", 0): 7, ("engine.cl", 100): 50, ("engine_cache.h", 39): 21}
    assert d1[("engine.cl", 100)] == 3 and d1[("engine_cache.h", 39)] == 5
    assert bcm[("engine.cl", 100)] == 2 and bcm[("engine_cache.h", 39)] == 1
    assert tool.source_line("engine_cache.h", 39) == cache.read_text().splitlines()[38].strip()[:80]
