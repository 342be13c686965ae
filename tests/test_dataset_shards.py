"""Building a data set from files at scale: shards merged equal a one-machine build file for file, worker processes
change no byte, a SIGKILLed build resumes to the same files, a broken file is reported and skipped, and bad shard
options or merges get one-line errors."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import trimesh

from poclab.cli import main
from poclab.data.dataset import ShapeDataset, read_index
from poclab.data.mesh_dataset import build_mesh_dataset, dataset_for, read_shard, shard_of
from poclab.data.shards import merge_shards, parse_shard
from poclab.errors import DatasetError

RES = 16  # the smallest resolution the command takes (a multiple of the tile size)


def _make_source(root: Path, per_category: int = 4) -> Path:
    """Three category folders of trimesh primitives written as OBJ, PLY and STL, and one broken OBJ."""
    makers = {
        "Balls": lambda k: trimesh.creation.icosphere(subdivisions=2, radius=1.0 + 0.2 * k),
        "boxes": lambda k: trimesh.creation.box(extents=(1.0, 1.0 + 0.3 * k, 2.0)),
        "rings": lambda k: trimesh.creation.torus(1.0, 0.25 + 0.05 * k),
    }
    for folder, make in makers.items():
        (root / folder).mkdir(parents=True)
        for k in range(per_category):
            make(k).export(root / folder / f"m{k}.{('obj', 'ply', 'stl')[k % 3]}")
    (root / "boxes" / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")  # a face on a vertex that is not there
    return root


def _files(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (hidden ones too), by relative path: what "identical, file for file" compares."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _meshes(source: Path, out: Path, *options: str) -> list[str]:
    return ["dataset", "meshes", str(source), "--out", str(out), "-r", str(RES), "--seed", "3", "--no-progress",
            *options]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return _make_source(tmp_path_factory.mktemp("src") / "meshes")


@pytest.fixture(scope="module")
def reference(source, tmp_path_factory) -> Path:
    """The one-machine, one-worker build of ``source``."""
    out = tmp_path_factory.mktemp("ref") / "data"
    assert main(_meshes(source, out)) == 0
    return out


def test_two_shards_merged_equal_a_one_machine_build(source, reference, tmp_path, capsys):
    shards = [tmp_path / f"shard{i}" for i in range(2)]
    for i, shard in enumerate(shards):
        assert main(_meshes(source, shard, "--shard", f"{i}/2")) == 0
        index = read_shard(shard)
        assert index["shapes"] and index["complete"] and not (shard / "index.json").exists()
        assert all(shard_of(e["source"], 2) == i for e in [*index["shapes"], *index["failures"]])
    assert "shard 0/2" in capsys.readouterr().out
    merged = tmp_path / "merged"
    assert main(["dataset", "merge", *map(str, shards[::-1]), "--out", str(merged), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "12 shapes at 16^3" in out and f"1 file failed (see {merged / 'failures.json'})" in out
    expected = _files(reference)
    assert {"index.json", "failures.json", ".lock"} <= set(expected) and len(expected) == 3 + 12
    assert _files(merged) == expected  # the shape files, the index (ids, splits, order) and the report, byte for byte
    assert len(ShapeDataset(merged, "all")) == 12

    # a merge resumes: a lost file is copied again, the rest kept, and the result is the same again
    lost = next((merged / "shapes").iterdir())
    lost.unlink()
    merge_shards(shards, merged, progress=False)
    assert _files(merged) == expected


def test_two_workers_write_the_same_files_as_one(source, reference, tmp_path):
    out = tmp_path / "two"
    assert main(_meshes(source, out, "--workers", "2")) == 0
    assert _files(out) == _files(reference)


def test_the_split_does_not_depend_on_the_shard_and_a_file_keeps_its_rank_when_it_fails(source, reference):
    index = read_index(reference)
    ranks = [e["id"] for e in index["shapes"] if e["category"] == "boxes"]
    # boxes/broken.obj sorts first in its folder: it takes rank 0, and the four boxes that build are ranks 1 to 4
    assert ranks == [f"boxes-{k:06d}" for k in range(1, 5)]
    assert index["count"] == len(index["shapes"]) == 12 and index["complete"]


def _descendants(pid: int) -> set[int]:
    """Process ids below ``pid`` (Linux /proc): the workers, and the fork server they may be forked from."""
    parents = {p: _stat(p)[1] for p in _processes()}
    found, frontier = set(), {str(pid)}
    while frontier:
        frontier = {str(p) for p, parent in parents.items() if parent in frontier} - {str(f) for f in found}
        found |= {int(p) for p in frontier}
    return found


def _processes() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def _stat(pid: int) -> list[str]:
    """(state, parent id, ...) of a process, or ["X", ""] once it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return ["X", ""]


def _alive(pid: int) -> bool:
    return _stat(pid)[0] not in ("X", "Z")  # a zombie has exited; only its new parent has not reaped it yet


@pytest.mark.slow  # a build in a subprocess with its worker pool, killed part way, then resumed
@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the process table from Linux /proc")
def test_a_sigkilled_build_resumes_to_the_same_files(tmp_path):
    source = _make_source(tmp_path / "meshes", per_category=6)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main(_meshes(source, whole, "-r", "32")) == 0
    command = [sys.executable, "-m", "poclab", *_meshes(source, killed, "-r", "32", "--workers", "2")]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while (len(list((killed / "shapes").glob("*.npz"))) < 2 and time.monotonic() < deadline
               and process.poll() is None):
            time.sleep(0.02)
        workers = _descendants(process.pid)
        assert process.poll() is None, "the build ended before it could be killed"
        assert len(workers) >= 2, "the build should be running with its worker pool"
        process.send_signal(signal.SIGKILL)  # no handler runs: the pool is not shut down, nothing is cleaned up
        process.wait(timeout=30)
        process.stderr.close()
        written = len(list((killed / "shapes").glob("*.npz")))
        assert 2 <= written < 18 and not read_index(killed)["complete"]
        # the workers see their build is gone and end themselves, rather than write on into the directory
        deadline = time.monotonic() + 30
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in workers if _alive(pid)], "worker processes outlived the killed build"
    finally:
        if process.poll() is None:
            process.kill()
        for pid in workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert main(_meshes(source, killed, "-r", "32", "--workers", "2")) == 0
    assert _files(killed) == _files(whole)


def test_a_broken_file_is_reported_and_skipped_and_strict_makes_it_an_error(source, reference, tmp_path, capsys):
    report = json.loads((reference / "failures.json").read_text())
    assert report["failed"] == 1 and [f["source"] for f in report["failures"]] == ["boxes/broken.obj"]
    reason = report["failures"][0]["reason"]
    assert reason.startswith("boxes/broken.obj: not a readable OBJ mesh") and "\n" not in reason
    assert str(source) not in reason  # named relative to the folder: the same report wherever the folder is
    assert all(e["source"] != "boxes/broken.obj" for e in read_index(reference)["shapes"])

    strict = tmp_path / "strict"
    assert main(_meshes(source, strict, "--strict")) == 1  # built all the same, then the exit status says so
    assert f"1 file failed (see {strict / 'failures.json'})" in capsys.readouterr().out
    assert _files(strict) == _files(reference)
    # a rerun of an unchanged folder does nothing, the known failure included; fixing the file builds it
    stamp = (strict / "index.json").stat().st_mtime_ns
    assert main(_meshes(source, strict)) == 0 and (strict / "index.json").stat().st_mtime_ns == stamp


def test_a_fixed_file_is_built_on_the_next_run_and_the_report_goes(tmp_path, capsys):
    source = _make_source(tmp_path / "meshes", per_category=1)
    out = tmp_path / "data"
    assert main(_meshes(source, out, "--strict")) == 1
    trimesh.creation.box().export(source / "boxes" / "broken.obj")
    assert main(_meshes(source, out, "--strict")) == 0
    assert "failed" not in capsys.readouterr().out.splitlines()[-1]
    assert not (out / "failures.json").exists() and len(read_index(out)["shapes"]) == 4
    # broken again: its shape (of the older contents) goes, and the set is what a fresh build of the folder gives
    (source / "boxes" / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    assert main(_meshes(source, out)) == 0
    assert main(_meshes(source, tmp_path / "fresh")) == 0
    assert _files(out) == _files(tmp_path / "fresh") and len(read_index(out)["shapes"]) == 3
    with pytest.raises(DatasetError, match="broken.obj"):  # the Python API refuses a bad file unless told to skip
        build_mesh_dataset(source, tmp_path / "api", resolution=RES, progress=False)


def _one_line_error(capsys) -> str:
    captured = capsys.readouterr()
    assert captured.err.startswith("poclab: error: ") and captured.err.count("\n") == 1, captured.err
    return captured.err


def test_bad_shard_options_and_merges_get_one_line_errors(source, reference, tmp_path, capsys):
    for bad, says in [("3/2", "0 <= I < N"), ("2/2", "the last of 2 is 1/2"), ("1/0", "0 <= I < N"),
                      ("x", "must be I/N"), ("1", "must be I/N"), ("-1/2", "must be I/N")]:
        assert main(_meshes(source, tmp_path / "bad", f"--shard={bad}")) == 2
        assert says in _one_line_error(capsys)
    assert not (tmp_path / "bad").exists()
    assert parse_shard(" 1 / 4 ") == (1, 4)

    s0, s1, s1_32 = tmp_path / "s0", tmp_path / "s1", tmp_path / "s1-32"
    assert main(_meshes(source, s0, "--shard", "0/2")) == 0
    assert main(_meshes(source, s1, "--shard", "1/2")) == 0
    assert main(_meshes(source, s1_32, "--shard", "1/2", "-r", "32")) == 0
    capsys.readouterr()
    out = tmp_path / "merged"
    cases = [
        ([s0, s1_32], "differ in resolution"),  # shards of different settings
        ([s0, s0], "are both shard 0/2"),  # one shard twice: they overlap
        ([s0], "shard 1/2 missing"),
        ([s0, reference], "holds no shard"),  # a data set is not a shard
        ([s0, s1, s0], "are both shard 0/2"),
    ]
    for shards, says in cases:
        assert main(["dataset", "merge", *map(str, shards), "--out", str(out), "--no-progress"]) == 2
        assert says in _one_line_error(capsys)
    assert not out.exists()

    # shards of one folder but another shard count overlap: their files are dealt otherwise
    s3 = tmp_path / "s0of3"
    assert main(_meshes(source, s3, "--shard", "0/3")) == 0
    capsys.readouterr()
    assert main(["dataset", "merge", str(s0), str(s3), "--out", str(out), "--no-progress"]) == 2
    assert "differ in shard count" in _one_line_error(capsys)
    # a shard of a folder that changed since: another file list
    grown = tmp_path / "grown"
    _make_source(grown, per_category=5)
    assert main(_meshes(grown, tmp_path / "g1", "--shard", "1/2")) == 0
    capsys.readouterr()
    assert main(["dataset", "merge", str(s0), str(tmp_path / "g1"), "--out", str(out), "--no-progress"]) == 2
    assert "source folder changed" in _one_line_error(capsys)
    # a shard relabelled as the other one: the same files in two shards; and a damaged shape file in a shard
    relabelled = tmp_path / "relabelled"
    shutil.copytree(s0, relabelled)
    index = json.loads((relabelled / "shard.json").read_text())
    (relabelled / "shard.json").write_text(json.dumps({**index, "shard": {"index": 1, "count": 2}}))
    assert main(["dataset", "merge", str(s0), str(relabelled), "--out", str(out), "--no-progress"]) == 2
    assert "the shards overlap" in _one_line_error(capsys)
    damaged = tmp_path / "damaged"
    shutil.copytree(s1, damaged)
    victim = next((damaged / "shapes").iterdir())
    victim.write_bytes(victim.read_bytes()[:100])
    assert main(["dataset", "merge", str(s0), str(damaged), "--out", str(out), "--no-progress"]) == 2
    assert f"shard file {victim} is missing or damaged" in _one_line_error(capsys)
    assert not out.exists()
    # an interrupted shard, a shard built into a data set, a data set built into a shard
    index = json.loads((s1 / "shard.json").read_text())
    (s1 / "shard.json").write_text(json.dumps({**index, "complete": False}))
    assert main(["dataset", "merge", str(s0), str(s1), "--out", str(out), "--no-progress"]) == 2
    assert "shard 1/2 in" in _one_line_error(capsys)
    assert main(_meshes(source, reference, "--shard", "0/2")) == 2
    assert "holds a data set, not a shard" in _one_line_error(capsys)
    assert main(_meshes(source, s0)) == 2
    assert "holds a shard" in _one_line_error(capsys)
    with pytest.raises(DatasetError, match="one shard of a data set; join all the shards"):
        dataset_for(s0, RES)  # `--data SHARD_DIR`: its .npz shape files are not sources
    assert main(_meshes(source, tmp_path / "w", "--workers", "0")) == 2
    assert "workers must be a positive integer" in _one_line_error(capsys)
