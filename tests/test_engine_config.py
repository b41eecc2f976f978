"""EngineConfig: spec defaults, cache geometry, TOML loading, validation messages, replace()."""

import dataclasses
import json

import pytest

from rtecl.engine.config import CACHES, PACKET, EngineConfig
from rtecl.errors import InputError

SPEC = {
    "units": 1, "threads": 64, "stack_entries": 32, "stack_spill": False, "trav_latency": 14, "trav_planes_per_cycle": 0,
    "geom_latency": 36, "geom_cycles_per_ray": 2, "geom_index_cycles": 1, "geom_skip_masked": False,
    "l1_node_kb": 32, "l1_node_ways": 4, "l1_node_line": 16,
    "l1_vertex_kb": 32, "l1_vertex_ways": 4, "l1_vertex_line": 16,
    "l2": False, "l2_kb": 1024, "l2_ways": 4, "l2_line": 64, "l2_latency": 100,
    "mem_latency": 600, "clock_ghz": 2.0, "io_latency": 0, "io_cycles_per_thread": 1,
    "mem_channels": 1, "mem_gbs": 0.0, "mem_row_bytes": 0, "mem_row_hit": 545, "mem_row_miss": 600,
    "treelets": False,
    "treelet_partition": "cost", "treelet_charge": 0.01, "treelet_crossing": "stop",
    "ray_stack_entries": 64, "scheduler": "lazy", "treelet_kb": 0, "launch_cycles": 0,
    "queue_capacity": 1 << 18, "staging_records": 1 << 16,
}


def test_defaults_are_the_spec():
    cfg = EngineConfig()
    assert cfg.as_dict() == SPEC
    assert PACKET == EngineConfig.PACKET == cfg.packet == 4
    json.dumps(cfg.as_dict())  # plain values only


def test_packet_is_read_only():
    with pytest.raises(AttributeError):
        EngineConfig().packet = 8
    with pytest.raises(dataclasses.FrozenInstanceError):
        EngineConfig().threads = 8


def test_default_cache_geometry():
    cfg = EngineConfig()
    assert cfg.sets("l1_node") == cfg.sets("l1_vertex") == 32768 // 16 // 4 == 512
    assert cfg.sets("l2") == 1048576 // 64 // 4 == 4096
    assert cfg.cache_geometry("l1_node") == (512, 4, 16)
    assert cfg.cache_geometry("l2") == (4096, 4, 64)
    with pytest.raises(InputError, match="l3"):
        cfg.sets("l3")


@pytest.mark.parametrize("table", [False, True])
def test_toml_round_trip(tmp_path, table):
    body = "threads = 16\nl2 = true\nl2_kb = 512\nclock_ghz = 1\nstack_spill = true\n"
    path = tmp_path / "engine.toml"
    path.write_text("[engine]\n" + body if table else body)
    cfg = EngineConfig.from_toml(path)
    assert (cfg.threads, cfg.l2, cfg.l2_kb, cfg.stack_spill) == (16, True, 512, True)
    assert cfg.clock_ghz == 1.0 and isinstance(cfg.clock_ghz, float)
    assert cfg.sets("l2") == 512 * 1024 // 64 // 4
    assert cfg.trav_latency == 14  # untouched keys keep the spec value
    assert cfg == EngineConfig(**{**SPEC, "threads": 16, "l2": True, "l2_kb": 512,
                                  "clock_ghz": 1.0, "stack_spill": True})


def test_toml_unknown_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("threads = 8\nthread_count = 8\n")
    with pytest.raises(InputError) as err:
        EngineConfig.from_toml(path)
    msg = str(err.value)
    assert str(path) in msg and "thread_count" in msg and "mem_latency" in msg
    assert "\n" not in msg


def test_toml_unknown_table_next_to_engine(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("threads = 8\n[engine]\nthreads = 4\n")
    with pytest.raises(InputError, match="engine"):
        EngineConfig.from_toml(path)


@pytest.mark.parametrize("line, field", [
    ('threads = "64"', "threads"),
    ("stack_spill = 1", "stack_spill"),
    ("l2 = 0", "l2"),
    ("mem_latency = 600.0", "mem_latency"),
    ('clock_ghz = "fast"', "clock_ghz"),
    ("threads = true", "threads"),
])
def test_toml_bad_type(tmp_path, line, field):
    path = tmp_path / "types.toml"
    path.write_text(line + "\n")
    with pytest.raises(InputError) as err:
        EngineConfig.from_toml(path)
    assert str(path) in str(err.value) and field in str(err.value)


def test_toml_unparsable_and_missing(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("threads = = 3\n")
    with pytest.raises(InputError, match="cannot parse as TOML") as err:
        EngineConfig.from_toml(path)
    assert str(path) in str(err.value)
    with pytest.raises(InputError, match="missing.toml"):
        EngineConfig.from_toml(tmp_path / "missing.toml")


@pytest.mark.parametrize("overrides, needles", [
    ({"l1_node_line": 24}, ["l1_node_line=24", "power of two"]),
    ({"l1_vertex_line": 8}, ["l1_vertex_line=8", "16"]),
    ({"l1_node_kb": 1, "l1_node_line": 2048}, ["l1_node_line=2048", "l1_node_kb=1"]),
    ({"l2_kb": 3, "l2_line": 2048}, ["l2_line=2048", "l2_kb=3"]),
    ({"l1_node_line": 128}, ["l2_line=64", "l1_node_line=128"]),
    ({"l2_line": 16, "l1_vertex_line": 32}, ["l2_line=16", "l1_vertex_line=32"]),
    ({"threads": 0}, ["threads=0", "at least 1 thread"]),
    ({"stack_entries": 0}, ["stack_entries=0"]),
    ({"mem_latency": -1}, ["mem_latency=-1"]),
    ({"l2_latency": -5}, ["l2_latency=-5"]),
    ({"trav_latency": 0}, ["trav_latency=0"]),
    ({"geom_latency": 0}, ["geom_latency=0"]),
    ({"geom_cycles_per_ray": 0}, ["geom_cycles_per_ray=0"]),
    ({"launch_cycles": -1}, ["launch_cycles=-1"]),
    ({"queue_capacity": 0}, ["queue_capacity=0", "at least 1"]),
    ({"staging_records": 0}, ["staging_records=0", "at least 1"]),
    ({"treelet_partition": "best"}, ["treelet_partition='best'", "cost, greedy, merged"]),
    ({"treelet_crossing": "jump"}, ["treelet_crossing='jump'", "stop, defer"]),
    ({"treelet_charge": -0.1}, ["treelet_charge=-0.1", "non-negative"]),
    ({"trav_planes_per_cycle": -1}, ["trav_planes_per_cycle=-1"]),
    ({"units": 0}, ["units=0", "at least 1 unit"]),
    ({"mem_gbs": -5.0}, ["mem_gbs=-5.0", "non-negative"]),
    ({"mem_channels": 0}, ["mem_channels=0", "at least 1 channel"]),
    ({"io_cycles_per_thread": 0}, ["io_cycles_per_thread=0"]),
    ({"l1_node_kb": 24}, ["l1_node_kb=24", "l1_node_ways=4", "l1_node_line=16", "384 sets",
                          "power of two"]),
    ({"l2_ways": 3}, ["l2_ways=3", "16384 lines"]),
    ({"l1_vertex_ways": 0}, ["l1_vertex_ways=0"]),
    ({"l2_kb": 0}, ["l2_kb=0"]),
    ({"clock_ghz": 0.0}, ["clock_ghz=0.0"]),
    ({"clock_ghz": float("inf")}, ["clock_ghz=inf"]),
    ({"clock_ghz": True}, ["clock_ghz=True"]),
    ({"threads": 4.0}, ["threads=4.0", "integer"]),
    ({"l2": 1}, ["l2=1"]),
])
def test_invalid_combinations(overrides, needles):
    with pytest.raises(InputError) as err:
        EngineConfig(**overrides)
    msg = str(err.value)
    assert msg.startswith("engine config: ") and "\n" not in msg
    for needle in needles:
        assert needle in msg


def test_l2_line_checked_with_l2_off():
    assert EngineConfig().l2 is False
    with pytest.raises(InputError, match="l2_line=16 is smaller than l1_node_line=32"):
        EngineConfig(l2_line=16, l1_node_line=32)


def test_valid_non_default_geometry():
    cfg = EngineConfig(l1_node_kb=8, l1_node_ways=2, l1_node_line=32, l2_line=128, l2_ways=8)
    assert cfg.cache_geometry("l1_node") == (128, 2, 32)
    assert cfg.cache_geometry("l2") == (1024, 8, 128)


def test_replace_ignores_none():
    base = EngineConfig(threads=16)
    cfg = base.replace(threads=None, mem_latency=300, l2=None, clock_ghz=None)
    assert (cfg.threads, cfg.mem_latency, cfg.l2, cfg.clock_ghz) == (16, 300, False, 2.0)
    assert base.mem_latency == 600  # the original is untouched
    assert base.replace() == base
    with pytest.raises(InputError, match="threads=0"):
        base.replace(threads=0)
    with pytest.raises(InputError, match="bogus"):
        base.replace(bogus=1)


def test_every_field_documented():
    fields = dataclasses.fields(EngineConfig)
    assert [f.name for f in fields] == list(SPEC)
    for f in fields:
        assert f.metadata["unit"].strip(), f.name
        assert len(f.metadata["help"]) > 10, f.name
    rows = EngineConfig.fields_help()
    assert len(rows) == len(fields)
    assert rows[0] == ("units", "int", 1, "units", fields[0].metadata["help"])
    assert {r[1] for r in rows} == {"int", "bool", "float", "str"}
    assert set(CACHES) == {"l1_node", "l1_vertex", "l2"}


def test_unknown_scheduler():
    with pytest.raises(InputError, match="scheduler='busiest': expected one of lazy, lazy-per-unit, largest"):
        EngineConfig(scheduler="busiest")
