"""rl_common: the file I/O that every package shares."""

import ast
import errno
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import rl_common
import rl_common.io as rl_io
from rl_common.io import atomic_path, recover, write_json

REPO = Path(__file__).parents[1]

#: the project's other packages, which all depend on rl_common; it can depend on none of them
PROJECT_PACKAGES = {"pomdp_envs", "offline_data", "futuredd_agent", "baselines", "benchmarking"}


def test_rl_common_imports_no_other_package_of_the_project():
    imported = set()
    for source in Path(rl_common.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(source.read_text())):
            if isinstance(node, ast.Import):
                imported |= {(source.name, alias.name.split(".")[0]) for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add((source.name, node.module.split(".")[0]))
    assert sorted((name, top) for name, top in imported if top in PROJECT_PACKAGES) == []


def _save(path, text):
    """A directory of three files, each holding ``text``, saved atomically at ``path``."""
    with atomic_path(path) as tmp:
        tmp.mkdir()
        for name in ("a", "b", "c"):
            (tmp / name).write_text(text)


def _read(path):
    return {p.name: p.read_text() for p in sorted(Path(path).iterdir())}


def _full_disk(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_write_json_on_a_full_disk_raises_an_oserror_naming_the_file_and_keeps_the_previous_one(tmp_path,
                                                                                               monkeypatch):
    path = tmp_path / "result.json"
    write_json(path, {"version": 1})
    monkeypatch.setattr(rl_io.os, "replace", _full_disk)
    with pytest.raises(OSError, match=re.escape(str(path))) as caught:
        write_json(path, {"version": 2})
    monkeypatch.undo()
    assert caught.value.errno == errno.ENOSPC
    assert json.loads(path.read_text()) == {"version": 1} and os.listdir(tmp_path) == ["result.json"]


def test_a_denied_permission_raises_a_permission_error_naming_the_file(tmp_path, monkeypatch):
    """(Root ignores a folder's mode, so the refusal is the temporary's creation, made to fail.)"""
    path = tmp_path / "result.json"
    write_json(path, {"version": 1})

    def denied(*args, dir=None, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), dir)

    monkeypatch.setattr(rl_io.tempfile, "mkdtemp", denied)
    with pytest.raises(PermissionError, match=re.escape(str(path))):
        write_json(path, {"version": 2})
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"version": 1} and os.listdir(tmp_path) == ["result.json"]


def test_a_directory_swap_that_fails_between_its_renames_puts_the_previous_version_back(tmp_path, monkeypatch):
    path = tmp_path / "saved"
    _save(path, "old")
    replace, calls = os.replace, []

    def full_at_the_second_rename(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # the new version's rename into place
            _full_disk()
        return replace(src, dst)

    monkeypatch.setattr(rl_io.os, "replace", full_at_the_second_rename)
    with pytest.raises(OSError, match=re.escape(str(path))) as caught:
        _save(path, "new")
    monkeypatch.undo()
    assert caught.value.errno == errno.ENOSPC
    assert _read(path) == {"a": "old", "b": "old", "c": "old"} and os.listdir(tmp_path) == ["saved"]


#: Saves at argv[1] (a directory if argv[2] is "dir", else a file), and waits to be killed once it has written part.
KILLED_WRITER = """
import sys, time
from rl_common.io import atomic_path
with atomic_path(sys.argv[1]) as tmp:
    if sys.argv[2] == "dir":
        tmp.mkdir()
        tmp = tmp / "a"
    tmp.write_text("partial")
    print("writing", flush=True)
    time.sleep(60)
"""

#: Swaps a directory in at argv[1], and waits to be killed between the two renames.
KILLED_MID_SWAP = """
import os, sys, time
import rl_common.io
replace = os.replace
def then_wait(src, dst):
    replace(src, dst)
    if str(dst).endswith(".old"):
        print("swapping", flush=True)
        time.sleep(60)
rl_common.io.os.replace = then_wait
with rl_common.io.atomic_path(sys.argv[1]) as tmp:
    tmp.mkdir()
    for name in ("a", "b", "c"):
        (tmp / name).write_text("new")
"""


def _writer(script, *args):
    """A process running ``script``, once it has said it is where a test kills it."""
    proc = subprocess.Popen([sys.executable, "-c", script, *map(str, args)], cwd=REPO, stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() in ("writing", "swapping")
    return proc


def _kill(proc):
    proc.kill()
    proc.wait()
    proc.stdout.close()


@pytest.mark.parametrize("kind", ["file", "dir"])
def test_the_temporaries_of_a_killed_writer_go_at_the_next_save_or_recover_and_a_live_ones_stay(tmp_path, kind):
    path = tmp_path / "saved"
    live = _writer(KILLED_WRITER, path, kind)
    try:
        recover(path)
        write_json(path.with_name("other.json"), {})
        assert len(list(tmp_path.glob(".saved.*.tmp"))) == 1  # a live writer's, and another path's save
    finally:
        _kill(live)
    assert len(list(tmp_path.glob(".saved.*.tmp"))) == 1
    recover(path)
    assert sorted(os.listdir(tmp_path)) == ["other.json"]
    _kill(_writer(KILLED_WRITER, path, kind))
    write_json(path, {}) if kind == "file" else _save(path, "next")
    assert sorted(os.listdir(tmp_path)) == ["other.json", "saved"]


def test_a_writer_killed_between_the_renames_leaves_what_recover_puts_back_and_cleans_up(tmp_path):
    path = tmp_path / "saved"
    _save(path, "old")
    _kill(_writer(KILLED_MID_SWAP, path))
    assert not path.exists() and (tmp_path / ".saved.old").is_dir() and list(tmp_path.glob(".saved.*.tmp"))
    assert _read(recover(path)) == {"a": "old", "b": "old", "c": "old"} and os.listdir(tmp_path) == ["saved"]


#: Saves a directory of three files at argv[1] argv[3] times, each file holding "<argv[2]> <i>", once argv[4] exists.
CONCURRENT_WRITER = """
import sys, time
from pathlib import Path
from rl_common.io import atomic_path
path, tag, times, go = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
while not go.exists():
    time.sleep(0.001)
for i in range(times):
    with atomic_path(path) as tmp:
        tmp.mkdir()
        for name in ("a", "b", "c"):
            (tmp / name).write_text(f"{tag} {i}")
"""


def test_two_processes_saving_one_directory_both_succeed_and_leave_one_complete_version(tmp_path):
    path, go, times = tmp_path / "saved", tmp_path / "go", 300
    writers = [subprocess.Popen([sys.executable, "-c", CONCURRENT_WRITER, str(path), tag, str(times), str(go)],
                                cwd=REPO, stderr=subprocess.PIPE, text=True) for tag in ("x", "y")]
    go.touch()
    try:
        errors = [writer.communicate(timeout=60)[1] for writer in writers]
    finally:
        for writer in writers:
            writer.kill()
    assert [writer.returncode for writer in writers] == [0, 0], errors
    assert set(_read(recover(path)).values()) in ({f"x {times - 1}"}, {f"y {times - 1}"})
    assert sorted(os.listdir(tmp_path)) == ["go", "saved"]
