"""The frames two OpenCL runtimes must agree on bit for bit, what each gives, and where two differ.

Each frame is small (24x16 pixels, 4 AO rays each) and together they cover what the engine can
be asked: tail and continuation shaders, the L2 and treelets on and off, two units, finite
bandwidth over two channels with open rows, every structure once (and a two-level image), both
vertex layouts. A frame's outcome is every counter (the frame's, each unit's), the cycles, the
bytes of each memory channel, the fill-latency histogram and the image; beside the frames, the
functional kernels' closest and any hits (t, prim, u, v) of each image's primary and AO rays.

    python tests/cross_runtime.py --device D --out F.json   # record one device's outcomes
    python tests/cross_runtime.py --compare A.json B.json   # where two records differ

``tests/data/cross_runtime_pocl.json`` is PoCL's record (its provenance inside). Where PoCL
cannot build (AMD family 26), it was recorded under user-mode emulation of an older CPU:

    RTECL_EXTRA_ICD=0 OPENBLAS_CORETYPE=SandyBridge qemu-x86_64 -cpu SandyBridge \\
        "$(which python)" tests/cross_runtime.py --device portable --out tests/data/cross_runtime_pocl.json

``EmulatedPoCL`` runs the same in the background of a test session.

(SandyBridge: no AVX2, because qemu 7.2's AVX2 emulation miscomputes numpy's AVX2 paths; OpenBLAS
would pick a kernel qemu cannot run. Intel's runtime does not build under qemu, hence
RTECL_EXTRA_ICD=0.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

#: name: (scene, structure, vertex layout, shader, EngineConfig fields)
FRAMES = {
    "bkd copies tail": ("room:0.02", "bkd", "copies", "tail", {}),
    "bkd16 indexed continuation L2 treelets": ("room:0.02", "bkd16", "indexed", "continuation",
                                               {"l2": True, "treelets": True}),
    "nbvh copies tail L2 treelets 2 units": ("room:0.02", "nbvh", "copies", "tail",
                                             {"l2": True, "treelets": True, "units": 2,
                                              "scheduler": "lazy-per-unit"}),
    "cbvh indexed continuation 2 channels open rows": ("room:0.02", "cbvh", "indexed", "continuation",
                                                       {"mem_channels": 2, "mem_gbs": 20.0,
                                                        "mem_row_bytes": 2048}),
    "bvh4 copies tail L2 2 units 2 channels open rows": ("room:0.02", "bvh4", "copies", "tail",
                                                         {"l2": True, "units": 2, "mem_channels": 2,
                                                          "mem_gbs": 40.0, "mem_row_bytes": 1024}),
    "cwbvh indexed tail treelets": ("room:0.02", "cwbvh", "indexed", "tail", {"treelets": True}),
    "bkd2 copies continuation L2 treelets": ("foliage:0.05", "bkd2", "copies", "continuation",
                                             {"l2": True, "treelets": True}),
}
WIDTH, HEIGHT, SPP = 24, 16, 4


def _bits(a: np.ndarray) -> list[int]:
    """An array's values as integers of its bits (a float's bits, not its value: -0.0 != 0.0)."""
    a = np.ascontiguousarray(a)
    return a.view(f"u{a.dtype.itemsize}").ravel().tolist() if a.dtype.kind == "f" else a.ravel().tolist()


def _scene_and_image(scene: str, accel: str, vertex_layout: str):
    from rtecl.accel import BuildParams, build
    from rtecl.procedural import BUILTIN_SCENES

    name, size = scene.split(":")
    sc = BUILTIN_SCENES[name](float(size))
    return sc, build(sc, accel, BuildParams(vertex_layout=vertex_layout))


def frame_outcome(rt, name: str) -> dict:
    """Everything frame ``name`` gives on ``rt``."""
    return run_outcome(rt, *FRAMES[name])


def run_outcome(rt, scene: str, accel: str, layout: str, shader: str, fields: dict, width: int = WIDTH,
                height: int = HEIGHT, spp: int = SPP) -> dict:
    """Everything one AO frame gives on ``rt``: ``scene`` a built-in with its size (room:0.02),
    ``fields`` the EngineConfig's."""
    from rtecl.camera import camera_for
    from rtecl.engine import EngineConfig, simulate
    from rtecl.host.ao import AOParams

    sc, img = _scene_and_image(scene, accel, layout)
    cam = dataclasses.replace(camera_for(sc), width=width, height=height)
    run = simulate(sc, img, rt, cam, AOParams(spp=spp), EngineConfig(**fields), shader=shader)
    f = run.frame
    return {"counters": f.counters, "cycles": int(f.cycles), "unit_counters": f.unit_counters,
            "channel_bytes": _bits(f.channel_bytes), "latency_histogram": _bits(f.latency_histogram),
            "image": _bits(run.image)}


def functional_outcome(rt, name: str) -> dict:
    """The functional kernels' hits of frame ``name``'s image: primary rays (closest hit), then
    their AO rays (any hit)."""
    from rtecl.camera import camera_for
    from rtecl.host.ao import AOParams, ao_rays
    from rtecl.trace import Tracer

    scene, accel, layout, _, _ = FRAMES[name]
    sc, img = _scene_and_image(scene, accel, layout)
    primary = dataclasses.replace(camera_for(sc), width=WIDTH, height=HEIGHT).rays()
    tracer = Tracer(img, rt)
    first = tracer.trace(primary)
    ao, _ = ao_rays(sc, primary, first.t, first.prim, np.arange(len(primary)), AOParams(spp=SPP))
    out = {}
    for kind, res in (("closest", first), ("any", tracer.trace(ao, any_hit=True))):
        out[kind] = {k: _bits(getattr(res, k)) for k in ("t", "prim", "u", "v", "nodes", "tris")}
    return out


def outcomes(rt, names=None) -> dict:
    """Every frame's outcome and its functional hits on ``rt``."""
    return {name: {"frame": frame_outcome(rt, name), "functional": functional_outcome(rt, name)}
            for name in names or FRAMES}


def differences(a, b, path: str = "") -> list[str]:
    """Where two outcomes differ: one line per differing leaf (for a list, its first differing
    index and how many differ)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}{k}: only in {'the first' if k in a else 'the second'}")
            else:
                out += differences(a[k], b[k], f"{path}{k}/")
        return out
    if isinstance(a, list) and isinstance(b, list) and a and not isinstance(a[0], (dict, list)):
        if len(a) != len(b):
            return [f"{path[:-1]}: {len(a)} against {len(b)} values"]
        bad = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
        return [f"{path[:-1]}: {len(bad)} of {len(a)} differ, first [{bad[0]}] {a[bad[0]]} against "
                f"{b[bad[0]]}"] if bad else []
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path[:-1]}: {len(a)} against {len(b)} entries"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}{i}/")]
    return [] if a == b else [f"{path[:-1]}: {a} against {b}"]


def compact(outcome):
    """``outcome`` with each list of numbers (an image, hits, a histogram) replaced by its length
    and a digest of its values, so that a record stays small; counters stay as they are."""
    import hashlib

    if isinstance(outcome, dict):
        return {k: compact(v) for k, v in outcome.items()}
    if isinstance(outcome, list) and outcome and not isinstance(outcome[0], (dict, list)):
        return {"n": len(outcome), "sha256": hashlib.sha256(json.dumps(outcome).encode()).hexdigest()}
    if isinstance(outcome, list):
        return [compact(v) for v in outcome]
    return outcome


def record(rt) -> dict:
    """A whole record: where it was taken, and the outcomes (compacted)."""
    from rtecl.versioning import model_version

    return {"provenance": rt.provenance(), "model_version": model_version(),
            "frames": list(FRAMES), "outcomes": compact(outcomes(rt))}


#: What qemu-user emulates for PoCL: LLVM 14 knows it, and it has no AVX2 (the module's docstring).
EMULATED_CPU = "SandyBridge"


class EmulatedPoCL:
    """PoCL's record of the frames, taken under qemu-user in a background process (where PoCL
    cannot build natively), so that it runs beside the rest of a test session: about 3 minutes
    on one core, most of it PoCL compiling the kernels under emulation."""

    def __init__(self, proc, out: Path, log):
        self.proc, self.out, self.log = proc, out, log

    @classmethod
    def start(cls, folder: Path):
        """The running job, or a string saying why there is none."""
        import os
        import shutil
        import subprocess

        from rtecl.device import all_devices
        from rtecl.opencl import icd
        from rtecl.opencl.probe import is_pocl, probe

        pocl = [d for d in all_devices() if is_pocl(d)]
        if not pocl:
            return "PoCL is not installed (pyopencl[pocl])"
        if any(probe(d).ok for d in pocl):
            return "PoCL builds natively here: test_every_runtime_gives_the_same_frames compares it live"
        qemu = shutil.which("qemu-x86_64")
        if qemu is None:
            return (f"PoCL cannot build here ({probe(pocl[0]).reason}) and qemu-user is not installed (apt-get "
                    f"install qemu-user) to run it under emulation: it is compared with its record only")
        # Intel's runtime does not run under qemu: the child gets the loader as the user set it.
        # Caches of its own (it may be killed mid-build if the session ends first), PoCL's kept
        # where the session keeps it, so that a second session compiles nothing again.
        env = dict(icd.unregistered(os.environ), OPENBLAS_CORETYPE=EMULATED_CPU, RTECL_CACHE=str(folder / "cache"),
                   XDG_CACHE_HOME=str(folder / "xdg"),
                   POCL_CACHE_DIR=os.environ.get("POCL_CACHE_DIR", str(folder / "pocl-cache")))
        env[icd.OPT_OUT] = "0"
        out, log = folder / "pocl.json", open(folder / "pocl.log", "w+")
        proc = subprocess.Popen([qemu, "-cpu", EMULATED_CPU, sys.executable, str(Path(__file__).resolve()),
                                 "--device", "portable", "--out", str(out)], stdout=log, stderr=subprocess.STDOUT,
                                env=env)
        return cls(proc, out, log)

    def record(self, timeout: float = 1200) -> dict:
        """The record, once the job is done; an AssertionError with its output if it failed."""
        code = self.proc.wait(timeout)
        self.log.seek(0)
        assert code == 0, f"PoCL under qemu exited {code}:\n" + self.log.read()[-3000:]
        return json.loads(self.out.read_text())

    def stop(self) -> None:
        """Kill the job if it still runs, and remove its folder."""
        import shutil

        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()
        shutil.rmtree(self.out.parent, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="index or name part (rtecl devices)")
    ap.add_argument("--out", default=None, help="write the device's record here (JSON)")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="where two records differ")
    args = ap.parse_args()
    if args.compare:
        a, b = (json.loads(open(p).read()) for p in args.compare)
        diff = differences(a["outcomes"], b["outcomes"])
        print("\n".join(diff) if diff else f"every frame's counters, image and hits are equal ({len(a['outcomes'])} frames)")
        return 1 if diff else 0
    from rtecl.device import runtime

    rt = runtime(args.device)
    rec = record(rt)
    text = json.dumps(rec, separators=(",", ":"), sort_keys=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(f"{len(rec['outcomes'])} frames on {rt.label}" + (f": {args.out}" if args.out else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
