"""The house rules of the code, checked from the code itself: no import circles, no module over
600 lines, ``rtecl --help`` without OpenCL, a flag for every engine parameter, a unit and a
description for every counter."""

import ast
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The package's folders (setup.cfg's package_dir) and the names they import as.
ROOTS = {"rtecl": REPO / "rtecl", "rtecl.host": REPO / "host", "rtecl.kernels": REPO / "kernels",
         "rtecl.scenes": REPO / "scenes"}
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    out = {}
    for package, root in ROOTS.items():
        for path in root.rglob("*.py"):
            parts = [p for p in path.relative_to(root).with_suffix("").parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


def _imports(name: str, path: Path, modules: dict) -> set[str]:
    """The rtecl modules that importing ``name`` runs, at module level or in a function (a
    circle through a function-level import is still a circle of the design), each with the
    packages whose ``__init__`` runs on the way."""
    def resolve(dotted: str) -> str | None:
        while dotted and dotted not in modules:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    found = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            targets = [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            hit = resolve(t)
            if hit is None:
                continue
            parts = hit.split(".")
            found.update(".".join(parts[:k]) for k in range(2, len(parts) + 1))
    return {m for m in found if m in modules and m != name and not name.startswith(m + ".")}


def test_no_import_circle():
    modules = _modules()
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    # Tarjan's strongly connected components: any of more than one module is a circle.
    index, low, stack, on, circles, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(graph)))
    for v in graph:
        if v not in index:
            visit(v)
    assert not circles, f"import circles: {circles}"


def test_the_host_shaders_and_the_engine_depend_one_way():
    modules = _modules()
    host = [m for m in modules if m.startswith("rtecl.host")]
    for m in host:
        engine = sorted(i for i in _imports(m, modules[m], modules) if i.startswith("rtecl.engine"))
        assert not engine, f"{m} imports {engine}: the host's shaders must not depend on the engine"


@pytest.mark.parametrize("name", sorted(_modules()))
def test_no_module_over_600_lines(name):
    lines = len(_modules()[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{name}: {lines} lines"


def test_help_loads_no_opencl():
    # `rtecl --help` defines every command and loads neither OpenCL nor numpy (it is fast); the
    # configuration, the records, the counters and the report need no OpenCL either.
    code = ("import sys\nfrom rtecl.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('pyopencl', 'numpy') if m in sys.modules))\n"
            "import rtecl.engine.config, rtecl.engine.records, rtecl.engine.report, rtecl.engine.counters\n"
            "print('pyopencl' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-2:] == ["[]", "False"], done.stdout


def test_every_engine_parameter_has_a_flag():
    from rtecl.cli import simulate
    from rtecl.config_options import flag
    from rtecl.engine.config import EngineConfig

    opts = {o for p in simulate.params for o in (*p.opts, *p.secondary_opts)}
    missing = [f.name for f in dataclasses.fields(EngineConfig) if flag(f.name) not in opts]
    assert not missing, f"fields without a flag: {missing}"
    assert {"--l1-kb", "--l1-ways", "--l1-line", "--no-l2", "--no-treelets"} <= opts


def test_every_counter_has_a_unit_and_a_description():
    from rtecl.engine import counters

    for c in counters.COUNTERS + counters.HOST_COUNTERS:
        assert c.unit.strip() and len(c.description.split()) >= 3, c
    assert len(set(counters.NAMES)) == len(counters.NAMES)


def test_a_runs_counters_are_all_declared(rt):
    import dataclasses as dc

    from rtecl.accel import build
    from rtecl.camera import camera_for
    from rtecl.engine import EngineConfig, simulate
    from rtecl.engine.counters import describe, dump
    from rtecl.host.ao import AOParams
    from rtecl.procedural import BUILTIN_SCENES

    sc = BUILTIN_SCENES["room"](0.02)
    cam = dc.replace(camera_for(sc), width=8, height=8)
    rec = simulate(sc, build(sc, "bkd"), rt, cam, AOParams(spp=2), EngineConfig(treelets=True)).record
    for name in rec["counters"]:
        describe(name)  # raises for an undeclared one
    text = dump(rec["counters"])
    assert len(text.splitlines()) == len(rec["counters"])
    assert any(line.split()[0] == "rays_finished" and line.split()[1] == f"{rec['rays']:,}" for line in text.splitlines())
