"""Bad input on the command line: one line naming the option or file and what is expected, exit
status 2, and (for outputs) before any work."""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_cli import one_line_error, run

FRAME = ("--scene", "tiny", "--width", "8", "--height", "8", "--spp", "1")


@pytest.fixture
def ray_files(tmp_path):
    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    zero = tmp_path / "zero.npy"
    np.save(zero, np.zeros((0, 8), np.float32))
    one = tmp_path / "one.npy"
    np.save(one, np.array([[0, 0, -5, 0, 0, 0, 1, 1e30]], np.float32))
    return empty, zero, one


def _error(capsys, *args):
    code, _, err = run(capsys, *args)
    return one_line_error(code, err)


def _late_error(capsys, *args):
    """The error of a command that fails after its work began (progress bars precede it)."""
    code, out, err = run(capsys, *args)
    errors = [part for line in err.splitlines() for part in line.split("\r") if part.startswith("rtecl: error:")]
    assert code == 2 and len(errors) == 1 and "Traceback" not in err, err
    assert err.rstrip().endswith(errors[0])
    return errors[0], out


def test_empty_and_zero_ray_files(capsys, ray_files, tmp_path):
    empty, zero, _ = ray_files
    out = str(tmp_path / "h.npz")
    line = _error(capsys, "trace", "--scene", "tiny", "--rays", str(empty), "--out", out)
    assert f"--rays {empty}: cannot read rays as a .npy array" in line
    line = _error(capsys, "trace", "--scene", "tiny", "--rays", str(zero), "--out", out)
    assert f"--rays {zero}: no rays (expected shape (N, 8) with N at least 1)" in line
    assert not Path(out).exists()


def test_trace_out_must_be_npz(capsys, ray_files, tmp_path):
    line = _error(capsys, "trace", "--scene", "tiny", "--rays", str(ray_files[2]), "--out", str(tmp_path / "hits"))
    assert line.endswith(f"--out {tmp_path / 'hits'}: expected a file name ending in .npz")
    assert not (tmp_path / "hits.npz").exists()


def test_frames_too_big(capsys, tmp_path):
    line = _error(capsys, "simulate", "--scene", "tiny", "--width", "200000", "--height", "200000")
    assert "--width 200000 --height 200000 --spp 16: 680,000,000,000 rays, more than the 4,294,967,296" in line
    line = _error(capsys, "render", "--scene", "tiny", "--width", "200000", "--height", "200000",
                  "--out", str(tmp_path / "a.png"))
    assert "--width 200000 --height 200000: a frame of 40,000,000,000 pixels needs at least" in line
    assert "GiB of host memory" in line and "GiB is available" in line
    # Within the ids, beyond the memory: 20000 x 20000 x 1 needs about 100 GiB.
    line = _error(capsys, "simulate", "--scene", "tiny", "--width", "20000", "--height", "20000", "--spp", "1")
    assert "a frame of 400,000,000 pixels needs at least" in line


@pytest.mark.parametrize("command, option, value", [
    ("simulate", "--ao-length", "nan"), ("render", "--ao-length", "inf"), ("simulate", "--clock-ghz", "nan"),
    ("simulate", "--mem-gbs", "nan"), ("simulate", "--treelet-charge", "-inf"),
])
def test_non_finite_numbers(capsys, tmp_path, command, option, value):
    extra = ("--out", str(tmp_path / "a.png")) if command == "render" else ()
    line = _error(capsys, command, *FRAME, option, value, *extra)
    assert f"'{option}'" in line and f"{value!r} is not a finite number" in line


def test_outputs_are_checked_before_any_work(capsys, tmp_path):
    # The scene does not exist: an error about the output proves it came first.
    for option in ("--json", "--image"):
        line = _error(capsys, "simulate", "--scene", "no_such_scene", option, "/no/such/folder/x.png")
        assert line.endswith(f"{option} /no/such/folder/x.png: the folder /no/such/folder does not exist")
    a_file = tmp_path / "file"
    a_file.write_text("")
    line = _error(capsys, "render", "--scene", "no_such_scene", "--out", str(a_file / "x.png"))
    assert f"--out {a_file / 'x.png'}: {a_file} is not a folder" in line
    line = _error(capsys, "simulate", "--scene", "no_such_scene", "--json", str(tmp_path))
    assert "'--json'" in line and "is a directory" in line
    line = _error(capsys, "reproduce", "--scenes", "no_such_scene", "--out", str(a_file / "r"))
    assert f"--out {a_file / 'r'}: {a_file} is a file, expected a folder" in line
    line = _error(capsys, "scene", "info", "no_such_scene", "--cache-dir", str(a_file / "c"))
    assert f"--cache-dir {a_file / 'c' / 'builds'}: {a_file} is a file, expected a folder" in line


@pytest.fixture
def read_only_folder(tmp_path):
    """A folder nobody may write into: mode 555, or (root ignores modes, and CI runs as root) a
    read-only tmpfs mounted there."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:
        ro.chmod(0o555)
        yield ro
        ro.chmod(0o755)
        return
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)],
                           capture_output=True, text=True) if shutil.which("mount") else None
    if mount is None or mount.returncode:
        pytest.skip("root writes into any folder of a writable filesystem, and a read-only tmpfs could "
                    f"not be mounted: {mount.stderr.strip() if mount else 'no mount command'} "
                    "(test_file_too_large_names_the_file_and_keeps_the_figures runs as root anyway)")
    try:
        yield ro
    finally:
        subprocess.run(["umount", str(ro)], check=True)


def test_read_only_folder(capsys, read_only_folder):
    ro = read_only_folder
    line = _error(capsys, "simulate", "--scene", "no_such_scene", "--json", str(ro / "x.json"))
    assert line.endswith(f"the folder {ro} is not writable")
    assert not (ro / "x.json").exists()


# A child process whose files may not grow past a limit (RLIMIT_FSIZE binds root too): it runs
# the command once unlimited (warming every cache, so nothing but the output is written after),
# then caps file sizes at half the output it wrote and runs the command again. SIGXFSZ ignored,
# the write fails with EFBIG instead of the signal killing the process.
_FILE_TOO_LARGE = """
import os, resource, signal, sys
from rtecl.cli import main

def cli(args):
    try:
        main(args)
    except SystemExit as e:
        return e.code
    return 0

warm, out, args = sys.argv[1], sys.argv[2], sys.argv[3:]
assert cli(args + ["--json", warm]) == 0
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = os.path.getsize(warm) // 2
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
print("=== limited", flush=True)
print("=== limited", file=sys.stderr, flush=True)
sys.exit(cli(args + ["--json", out]))
"""


def test_file_too_large_names_the_file_and_keeps_the_figures(tmp_path):
    warm, out = tmp_path / "warm.json", tmp_path / "out.json"
    child = subprocess.run([sys.executable, "-c", _FILE_TOO_LARGE, str(warm), str(out), "simulate", *FRAME],
                           capture_output=True, text=True, timeout=600)
    assert child.returncode == 2, child.stderr
    first, _, limited = child.stdout.partition("=== limited\n")
    err = child.stderr.partition("=== limited\n")[2]
    errors = [part for line in err.splitlines() for part in line.split("\r") if part.startswith("rtecl: error:")]
    assert len(errors) == 1 and "Traceback" not in err and err.rstrip().endswith(errors[0]), err
    assert errors[0] == f"rtecl: error: --json {out}: cannot write: {os.strerror(errno.EFBIG)}"
    # Nothing lost: the limited run printed every figure before its write failed, the same
    # figures as the unlimited run (host timings aside).
    def figures(text):
        return [line for line in text.splitlines() if line.strip() and not line.startswith(("host seconds", "simulated "))]
    assert "throughput [Mrays/s]" in limited and figures(limited) == figures(first)
    record = json.loads(warm.read_text())
    for name in ("rays", "cycles"):
        assert [name, f"{record[name]:,}"] in [line.split() for line in limited.splitlines()]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_disk_full_names_the_file(capsys, tmp_path):
    full_png = tmp_path / "full.png"
    full_png.symlink_to("/dev/full")
    line, out = _late_error(capsys, "simulate", *FRAME, "--json", "/dev/full")
    assert line.endswith("--json /dev/full: cannot write: No space left on device")
    assert "throughput" in out  # the figures were printed before the write failed: nothing lost
    line, _ = _late_error(capsys, "simulate", *FRAME, "--image", str(full_png))
    assert line.endswith(f"--image {full_png}: cannot write: No space left on device")
    line, _ = _late_error(capsys, "render", *FRAME, "--out", str(full_png))
    assert line.endswith(f"--out {full_png}: cannot write: No space left on device")
    line, _ = _late_error(capsys, "scene", "info", "tiny", "--accel", "bkd", "--json", "/dev/full")
    assert line.endswith("--json /dev/full: cannot write: No space left on device")


@pytest.mark.parametrize("args, expected", [
    (("--threads", "100000"), "threads=100000: expected at most 4096 threads per unit"),
    (("--spp", "40000"), "'--spp': 40000 is not in the range 1<=x<=32767"),
    (("--seed", "-1"), "'--seed': -1 is not in the range 0<=x<="),
    (("--mem-latency", "99999999999"), "mem_latency=99999999999: expected at most 2147483647"),
    (("--queue-capacity", "1000000000"), "the engine's input queue (queue_capacity=1000000000) needs"),
    (("--l1-kb", "67108864"), "one unit needs 131072 MiB (threads=64"),
    (("--shader", "continuation", "--in-flight", "5"), "--in-flight 5: expected at most --spp (1)"),
    (("--cache-dir", "/dev/null/c"), "--cache-dir /dev/null/c/builds: /dev/null is a file, expected a folder"),
    (("--config", "/no/such.toml"), "/no/such.toml: cannot read"),
    (("--units", "0"), "'--units': 0 is not in the range x>=1"),
    (("--model", "rtl"), "Invalid value for '--model': 'rtl' is not one of 'opencl', 'reference'"),
    (("--model", "reference", "--width", "512", "--height", "512", "--spp", "16"),
     "--model reference: --width 512 --height 512 --spp 16 is 4,456,448 rays, more than the 12,000 it runs in "
     "about a minute (e.g. --width 26 --height 26 at --spp 16)"),
    (("--model", "reference", "--parts", "2"), "--parts 2: the reference model runs the exact frame only"),
    (("--l1-ports", "0"), "Invalid value for '--l1-ports': '0': expected a positive whole number of line "
                          "requests per cycle, or unlimited"),
    (("--l2-ports", "-1"), "Invalid value for '--l2-ports': '-1': expected a positive whole number"),
    (("--l2-banks", "3"), "Invalid value for '--l2-banks': '3': expected a power of two, at least 1"),
    (("--l1-node-line", "48"), "Invalid value for '--l1-node-line': '48': expected a power of two"),
])
def test_simulate_options(capsys, args, expected):
    assert expected in _error(capsys, "simulate", *FRAME, *args)


@pytest.mark.parametrize("args, expected", [
    (("--scenes", ""), "--scenes '': expected comma-separated scene names, none empty"),
    (("--scenes", "tiny,,room"), "--scenes 'tiny,,room': expected comma-separated scene names"),
    (("--jobs", "100000"), "--jobs 100000: expected at most"),
    (("--jobs", "0"), "'--jobs': 0 is not in the range x>=1"),
    (("--study", "nope"), "'--study': 'nope' is not one of 'design', 'units'"),
])
def test_reproduce_options(capsys, tmp_path, args, expected):
    assert expected in _error(capsys, "reproduce", "--quick", "--out", str(tmp_path / "r"), *args)
    assert not (tmp_path / "r").exists()


def test_usage_errors_are_one_line(capsys):
    line = _error(capsys, "simulate", "--no-such-option")
    assert line.startswith("rtecl: error: No such option") and "--no-such-option" in line
