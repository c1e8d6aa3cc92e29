"""`pointact import libero` on HDF5 files that are not what it needs: exit 1 and one line on stderr
that names the file and what is wrong (no traceback), before any simulator starts."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pointact.cli.main import main
from tests.conftest import REPO_ROOT

h5py = pytest.importorskip("h5py")
try:
    from libero.libero import benchmark

    TASK = benchmark.get_benchmark_dict()["libero_spatial"]().get_task_names()[0]
except ImportError:  # the file checks before the task lookup still run
    TASK = None


def _demo_file(path, *, with_data=True, actions=8, states=8, drop=()):
    with h5py.File(path, "w") as f:
        if not with_data:
            f.create_group("not_data")
            return path
        data = f.create_group("data")
        if TASK is not None:
            data.attrs["bddl_file_name"] = f"libero/bddl_files/libero_spatial/{TASK}.bddl"
        grp = data.create_group("demo_0")
        if "actions" not in drop:
            grp.create_dataset("actions", data=np.zeros((actions, 7)))
        if "states" not in drop:
            grp.create_dataset("states", data=np.zeros((states, 79)))
    return path


def _import(capsys, *paths) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["import", "libero", *map(str, paths), "--out", str(paths[0].parent / "store"), "--no-progress"])
    return code, capsys.readouterr().err.strip()


def test_a_file_that_is_not_hdf5_names_itself_through_the_real_process(tmp_path):
    bad = tmp_path / "notes.hdf5"
    bad.write_text("these are my notes, not demonstrations")
    proc = subprocess.run([sys.executable, "-m", "pointact.cli.main", "import", "libero", str(bad), "--out",
                           str(tmp_path / "store"), "--no-progress"], capture_output=True, text=True, timeout=120,
                          cwd=REPO_ROOT)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"pointact import libero: {bad} cannot be read as HDF5"), last
    assert "is it a LIBERO demonstration file?" in last


def test_missing_file(tmp_path, capsys):
    code, err = _import(capsys, tmp_path / "gone_demo.hdf5")
    assert code == 1 and err == f"pointact import libero: LIBERO HDF5 file not found: {tmp_path / 'gone_demo.hdf5'}"


def test_no_data_group(tmp_path, capsys):
    path = _demo_file(tmp_path / "x_demo.hdf5", with_data=False)
    code, err = _import(capsys, path)
    assert code == 1 and err == f"pointact import libero: {path} has no 'data' group; is it a LIBERO demonstration file?"


@pytest.mark.skipif(TASK is None, reason="LIBERO not installed: the task lookup needs its suites")
@pytest.mark.parametrize(("kw", "message"), [
    ({"drop": ("actions",)}, "data/demo_0 has no 'actions' dataset (LIBERO schema: actions, states, obs)"),
    ({"actions": 8, "states": 6}, "data/demo_0 has 8 actions and 6 states; they must match"),
    ({"actions": 0, "states": 0}, "data/demo_0 has 0 actions and 0 states"),
], ids=["no-actions", "length-mismatch", "empty"])
def test_malformed_demo(tmp_path, capsys, kw, message):
    path = _demo_file(tmp_path / "x_demo.hdf5", **kw)
    code, err = _import(capsys, path)
    assert code == 1 and err.startswith(f"pointact import libero: {path}: {message}"), err
    assert not (tmp_path / "store").exists()  # nothing half-written


@pytest.mark.skipif(TASK is None, reason="LIBERO not installed: the task lookup needs its suites")
def test_unknown_task(tmp_path, capsys):
    path = tmp_path / "stack_the_moon_demo.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data").create_group("demo_0")
    code, err = _import(capsys, path)
    assert code == 1 and "task 'stack_the_moon' is in none of the LIBERO suites" in err and "--suite" in err, err
    assert json.dumps(err).count("\\n") == 0
