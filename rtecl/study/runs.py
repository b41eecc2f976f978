"""What a study runs: its scenes, its configurations (``Run``) and the lists they are made from.

Studies (``STUDIES``), per scene:

- ``design`` (default), SPEC §6: shader model (tail, continuation) x L2 (off, on) x treelets
  (off, on) on the B-KD tree, plus tail with treelets on the node BVH and the child BVH, L2 off
  and on, with one cycle per node test (SPEC §1.2) and with the area-aware cost (4 plane tests
  per cycle): 16 runs.
- ``units``, SPEC §7: tail shaders on the B-KD tree with 1, 2, 4, 8, 16 units x L2 off, 1 MB,
  4 MB x treelets off, or on with each scheduler x unlimited memory bandwidth and a GPU memory of
  the design's era (``ERA_MEMORY``), and without treelets the era's memory with finite ports and
  banks (``PORTS_AND_BANKS``): 135 runs.
- ``formats``, issue 10's node and vertex formats: tail shaders with L2 (off, on) x treelets (off,
  on) on every structure of ``FORMAT_ACCELS`` with each vertex layout (``copies``, ``indexed``):
  48 runs.
"""

from __future__ import annotations

import dataclasses

#: Scenes of each study when none are given (the design's optional ones when a user has them).
DEFAULT_SCENES = {"design": ("conference", "sponza", "sibenik", "foliage"), "units": ("conference", "foliage"),
                  "formats": ("conference", "sponza", "foliage")}
OPTIONAL_SCENES = ("fairyforest", "kitchen")

#: Quick mode: every run at this resolution (a smoke test of the whole campaign).
QUICK_SIZE = (32, 32)

#: Plane tests per cycle of the area-aware runs (a B-KD node test then takes 1 cycle, a node-BVH
#: one 2, a child-BVH one 3).
AREA_AWARE = 4

#: A GPU memory of the design's era: NVIDIA's GF100 (GeForce GTX 480, 2010), a 384-bit GDDR5
#: bus at 3.7 Gb/s per pin (177.4 GB/s) behind six 64-bit controllers.
ERA_MEMORY = {"mem_gbs": 177.4, "mem_channels": 6}

#: Finite cache ports beside the era's memory: one line request a cycle per L1, and one L2 bank
#: (one access a cycle) per 4 units, as a shared L2's banks grow with its clients.
UNITS_PER_L2_BANK = 4


def ports_and_banks(units: int) -> dict:
    """The finite ports and banks of a machine of ``units`` units."""
    return {"l1_ports": 1, "l2_ports": 1, "l2_banks": max(1, units // UNITS_PER_L2_BANK)}


UNIT_COUNTS = (1, 2, 4, 8, 16)
L2_SIZES_KB = (0, 1024, 4096)  # 0: no L2

#: The formats study's structures: the binary trees with 32 B and 16 B B-KD nodes, the node and
#: child BVHs, the 4-wide and the compressed 8-wide BVH (in table order).
FORMAT_ACCELS = ("bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh")

#: The vertex layout every study but the formats one uses (BuildParams' default): a run with it
#: keeps the label and key it had before runs named their vertex layout.
DEFAULT_VERTEX_LAYOUT = "copies"


@dataclasses.dataclass(frozen=True)
class Run:
    """One configuration of a study on one scene: a structure, a shader model, the
    EngineConfig fields it sets (name, value pairs) and the structure's vertex layout."""

    scene: str
    accel: str
    shader: str
    options: tuple = ()
    vertex_layout: str = DEFAULT_VERTEX_LAYOUT

    @property
    def build_params(self):
        """The BuildParams of the run's structure (the builders' defaults but the vertex layout)."""
        from rtecl.accel import BuildParams

        return BuildParams(vertex_layout=self.vertex_layout)

    @property
    def config(self):
        from rtecl.engine import EngineConfig

        return EngineConfig(**dict(self.options))

    @property
    def label(self) -> str:
        """The run's name in tables and plots."""
        o = dict(self.options)
        words = [self.accel]
        if self.vertex_layout != DEFAULT_VERTEX_LAYOUT:  # so that other studies' labels stay as they were
            words.append(f"{self.vertex_layout} vertices")
        words.append(self.shader)
        if "units" in o:
            words.append(f"{o['units']} unit{'s' if o['units'] > 1 else ''}")
        if o.get("l2"):
            words.append(f"L2 {o.get('l2_kb', 1024) // 1024} MB" if "l2_kb" in o else "L2 on")
        else:
            words.append("L2 off")
        words.append(f"treelets {'on' if o.get('treelets') else 'off'}")
        if o.get("treelets") and "scheduler" in o:
            words.append(o["scheduler"])
        if o.get("mem_gbs"):
            words.append(f"{o['mem_gbs']:g} GB/s")
        if o.get("l1_ports"):
            words.append(f"{o['l1_ports']} port{'s' if o['l1_ports'] > 1 else ''} per L1, {o['l2_banks']} L2 "
                         f"bank{'s' if o['l2_banks'] > 1 else ''}")
        if o.get("trav_planes_per_cycle"):
            words.append(f"area-aware {o['trav_planes_per_cycle']}")
        return " ".join(words)


def design_runs(scene: str) -> list[Run]:
    """The design's 16 runs of one scene, in table order."""
    out = [Run(scene, "bkd", sh, (("l2", l2), ("treelets", tl))) for tl in (False, True)
           for sh in ("continuation", "tail") for l2 in (False, True)]
    out += [Run(scene, accel, "tail", (("l2", l2), ("treelets", True), ("trav_planes_per_cycle", planes)))
            for accel in ("nbvh", "cbvh") for planes in (0, AREA_AWARE) for l2 in (False, True)]
    return out


def unit_runs(scene: str) -> list[Run]:
    """The units study's 135 runs of one scene."""
    from rtecl.host.scheduler import SCHEDULERS

    out = []
    for memory, ports in (({}, False), (ERA_MEMORY, False), (ERA_MEMORY, True)):
        for l2_kb in L2_SIZES_KB:
            l2 = (("l2", True), ("l2_kb", l2_kb)) if l2_kb else (("l2", False),)
            setups = [(False, "lazy")] + ([] if ports else [(True, s) for s in SCHEDULERS])
            for treelets, scheduler in setups:
                for n in UNIT_COUNTS:
                    finite = ports_and_banks(n).items() if ports else ()
                    out.append(Run(scene, "bkd", "tail", (("units", n), *l2, ("treelets", treelets),
                                                          ("scheduler", scheduler), *memory.items(), *finite)))
    return out


def formats_runs(scene: str) -> list[Run]:
    """The formats study's 48 runs of one scene, in table order: per structure and vertex
    layout, treelets off and on, L2 off and on."""
    from rtecl.accel.params import VERTEX_LAYOUTS

    return [Run(scene, accel, "tail", (("l2", l2), ("treelets", tl)), vertex_layout=layout)
            for accel in FORMAT_ACCELS for layout in VERTEX_LAYOUTS for tl in (False, True) for l2 in (False, True)]


STUDIES = {"design": design_runs, "units": unit_runs, "formats": formats_runs}
