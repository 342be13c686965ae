"""Training at scale: memory-mapped caches read row by row, the latent cache encoded by several processes, the peak
memory in the run directory, and the paper preset end to end on a CPU (the research path, before any GPU is booked).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
import trimesh

from poclab.cli import main as cli_main
from poclab.geometry.sdf import mesh_to_sdf
from poclab.mapped_cache import reserved_memmap
from poclab.models.checkpoint import load_checkpoint
from poclab.train import latent_cache
from poclab.train.engine import LossLog
from poclab.train.latent_cache import build_latent_cache, latent_cache_path, read_only, read_rows
from poclab.train.train_slt import SLTTrainConfig, train_slt
from poclab.train.train_vae import VAETrainConfig, train_vae
from conftest import MeshRecord, free_port, join_or_fail
from test_checkpoint import small_config

RESOLUTION = 32
PAPER_E2E_BUDGET_S = 600  # the paper preset's end-to-end test on two CPU cores (measured: docs/training.md)
PAPER_DISK_BYTES = 12 * 2**30  # room for its data set and checkpoints, with a margin (docs/performance.md, "Disk")


@pytest.fixture(scope="module")
def records() -> list[MeshRecord]:
    meshes = [trimesh.creation.icosphere(2, radius=r) for r in (0.3, 0.45, 0.6)]
    meshes += [trimesh.creation.box((1.2, 0.6, 0.9)), trimesh.creation.box((0.5, 1.1, 0.7))]
    return [MeshRecord(f"shape{i}", mesh_to_sdf(m, RESOLUTION), np.asarray(m.vertices), np.asarray(m.faces))
            for i, m in enumerate(meshes)]


@pytest.fixture(scope="module")
def pvae(records, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("pvae")
    settings = VAETrainConfig(steps=1, batch=4, lr=3e-3, warmup=1, surface_tiles=4, log_every=1)
    train_vae(small_config(), records, run, settings, progress=False)
    return run / "pvae.pt"


def _cache_file(path: Path, rows: int, row_shape: tuple[int, ...]) -> np.ndarray:
    """A float32 .npy file whose row i holds i + (position within the row) / 1e4, returned memory-mapped."""
    out = reserved_memmap(path, np.float32, (rows, *row_shape))  # a full disk: an error, not a Bus error
    pattern = (np.arange(int(np.prod(row_shape)), dtype=np.float32) / 1e4).reshape(row_shape)
    for start in range(0, rows, 256):
        stop = min(rows, start + 256)
        out[start:stop] = np.arange(start, stop, dtype=np.float32).reshape(-1, *([1] * len(row_shape))) + pattern
    out.flush()
    del out
    return np.load(path, mmap_mode="r")


def test_read_rows_reads_the_rows_indexing_gives_from_a_map_or_an_array(tmp_path):
    mapped = _cache_file(tmp_path / "c.npy", 37, (4, 3))
    indices = np.array([5, 0, 36, 5, -1, 12])  # repeats and a negative index, as numpy allows
    rows = read_rows(mapped, indices)
    assert type(rows) is np.ndarray and rows.flags.writeable and rows.dtype == np.float32
    np.testing.assert_array_equal(rows, np.asarray(mapped)[indices])
    np.testing.assert_array_equal(read_rows(np.load(tmp_path / "c.npy"), indices), rows)  # an array in memory
    copy_on_write = np.load(tmp_path / "c.npy", mmap_mode="c")
    copy_on_write[5] = -1  # this process's copy of row 5: read_rows sees it, the file does not hold it
    np.testing.assert_array_equal(read_rows(copy_on_write, indices), np.where(indices[:, None, None] == 5, -1, rows))
    assert read_only(copy_on_write).mode == "r" and read_only(rows) is rows
    np.testing.assert_array_equal(read_rows(read_only(copy_on_write), indices), rows)
    np.testing.assert_array_equal(read_rows(mapped[10:], np.array([0, 2])), np.asarray(mapped)[[10, 12]])  # a view
    assert read_rows(mapped, np.array([], np.int64)).shape == (0, 4, 3)
    with pytest.raises(IndexError, match="out of range"):
        read_rows(mapped, np.array([37]))


def test_the_latent_cache_is_memory_mapped_and_unchanged_by_a_caller_writing_to_it(records, pvae, tmp_path):
    latents = build_latent_cache(records, pvae, small_config(), tmp_path, progress=False)
    assert isinstance(latents, np.memmap) and latents.shape[0] == len(records)
    on_disk = np.load(latents.filename).copy()
    latents[0] += 1  # copy-on-write: this process's pages only
    np.testing.assert_array_equal(np.load(latents.filename), on_disk)
    assert latent_cache_path(tmp_path, pvae, latent_cache.dataset_fingerprint(records)) == Path(latents.filename)


def test_a_run_records_its_peak_memory_beside_an_unchanged_loss_log(records, pvae, tmp_path):
    settings = SLTTrainConfig(steps=3, batch=2, lr=3e-3, warmup=1, log_every=1)
    result = train_slt(small_config(), records, pvae, tmp_path / "run", settings, cache_dir=tmp_path / "cache",
                       progress=False)
    log = LossLog.read(tmp_path / "run" / "log.csv")
    assert list(log[0]) == ["step", "lr", "loss", "l1_masked", "l1_known"]
    memory = LossLog.read(tmp_path / "run" / "memory.csv")
    assert [row["step"] for row in memory] == [0, 1, 2]
    assert all(row["peak_rss_mb"] > 50 for row in memory) and "private_mb" in memory[0]
    assert result.memory == {key: value for key, value in memory[-1].items() if key != "step"}
    # a resumed run drops the memory rows written after its checkpoint, as the loss log does
    train_slt(small_config(), records, pvae, tmp_path / "cut", replace(settings, stop_at=2),
              cache_dir=tmp_path / "cache", progress=False)
    train_slt(small_config(), records, pvae, tmp_path / "cut", settings, cache_dir=tmp_path / "cache",
              resume=True, progress=False)
    assert [row["step"] for row in LossLog.read(tmp_path / "cut" / "memory.csv")] == [0, 1, 2]
    assert LossLog.read(tmp_path / "cut" / "log.csv") == log


# --- several processes encode one cache -------------------------------------------------------------------------


def _encode_worker(rank: int, port: int, records: list[MeshRecord], vae: str, cache: str) -> None:
    """One rank of two: encodes its share of the shapes (one shape per part) and says how many it encoded."""
    from poclab.train.engine import Distributed

    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    latent_cache.CHUNK_SHAPES = 1  # five parts, so that each rank has some
    encoded = []
    real = latent_cache.encode_grid
    latent_cache.encode_grid = lambda *args, **kwargs: encoded.append(1) or real(*args, **kwargs)
    dist = Distributed.from_env()
    latents = build_latent_cache(records, vae, small_config(), cache, progress=False, dist=dist)
    assert isinstance(latents, np.memmap)
    Path(cache, f"rank{rank}.encoded").write_text(str(len(encoded)))
    np.save(Path(cache) / f"rank{rank}.seen.npy", np.asarray(latents))
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_two_gloo_processes_encode_their_shares_into_the_one_process_cache(records, pvae, tmp_path):
    alone = np.asarray(build_latent_cache(records, pvae, small_config(), tmp_path / "alone", progress=False))
    cache = tmp_path / "two"
    cache.mkdir()
    context = mp.start_processes(_encode_worker, args=(free_port(), records, str(pvae), str(cache)),
                                 nprocs=2, join=False, start_method="spawn")
    join_or_fail(context, "the two encoding processes")
    assert [int((cache / f"rank{r}.encoded").read_text()) for r in (0, 1)] == [3, 2]  # shapes 0, 2, 4 and 1, 3
    (final,) = cache.glob("latents-*.npy")
    assert final.read_bytes() == next((tmp_path / "alone").glob("latents-*.npy")).read_bytes()
    for rank in (0, 1):
        np.testing.assert_array_equal(np.load(cache / f"rank{rank}.seen.npy"), alone)
    assert not list(cache.glob("*.parts")) and not list(cache.glob(".*.tmp"))


# --- the memory bar -------------------------------------------------------------------------------------------

MEMORY_PROBE = textwrap.dedent("""
    import json, sys
    import numpy as np
    from poclab.models.config import ModelConfig
    from poclab.train.engine import Distributed, memory_usage, step_batches
    from poclab.train.latent_cache import build_latent_cache, read_only
    from poclab.train.train_slt import batch_rows

    cache, vae, shapes, steps, batch = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    before = memory_usage()
    latents = read_only(build_latent_cache([None] * shapes, vae, ModelConfig.preset("tiny"), cache, progress=False,
                                           data_fingerprint="fake"))  # as train_slt opens it
    seen = set()
    for step, indices in step_batches(shapes, batch, 0, 0, Distributed()):
        if step >= steps:
            break
        tokens = batch_rows(latents, indices)  # what a training step reads
        assert (tokens[:, 0, 0].numpy() == indices).all()
        seen.update(indices.tolist())
    after = memory_usage()
    whole = np.load(latents.filename)  # the cache read whole, as before it was memory-mapped: the probe sees it
    loaded = memory_usage()
    print(json.dumps(dict(before=before, after=after, loaded=loaded, seen=len(seen))))
""")


@pytest.mark.slow
def test_reading_every_row_of_a_memory_mapped_cache_grows_a_process_by_less_than_a_tenth_of_it(tmp_path):
    # A fake latent cache of the tiny preset (64 tokens of 512 numbers, 128 KiB a shape) of 1 GiB, read through the
    # training path for more than an epoch of batches of 64: every row is read at least once.
    shapes, batch = 8192, 64
    steps = shapes // batch + 8
    vae = tmp_path / "pvae.pt"
    vae.write_bytes(b"a stand-in: the cache key hashes the file's bytes")
    path = latent_cache_path(tmp_path, vae, "fake")
    _cache_file(path, shapes, (64, 512))
    size_mb = path.stat().st_size / 2**20
    started = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(tmp_path), str(vae), str(shapes), str(steps),
                          str(batch)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    usage = json.loads(out.stdout.strip().splitlines()[-1])
    assert usage["seen"] == shapes
    peak_growth = usage["after"]["peak_rss_mb"] - usage["before"]["peak_rss_mb"]
    private_growth = usage["after"]["private_mb"] - usage["before"]["private_mb"]
    report = (f"cache {size_mb:.0f} MiB: peak RSS +{peak_growth:.1f} MiB ({peak_growth / size_mb:.3f}), private "
              f"+{private_growth:.1f} MiB ({private_growth / size_mb:.3f}) in {time.perf_counter() - started:.1f} s")
    print(report)
    assert peak_growth < 0.1 * size_mb and private_growth < 0.1 * size_mb, report
    # the probe itself would have seen the cache read whole
    assert usage["loaded"]["peak_rss_mb"] - usage["before"]["peak_rss_mb"] > 0.9 * size_mb, usage


# --- the paper preset end to end --------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_paper_preset_builds_trains_completes_and_evaluates_on_a_cpu(tmp_path, capsys):
    """Four meshes at 128^3: the data set, one step of the paper P-VAE (62.6M parameters) and of the paper SLT
    (545.7M, AdamW: some 9 GB with its gradients and moments), a completion and an evaluation, through the CLI."""
    free = shutil.disk_usage(tmp_path).free
    assert free > PAPER_DISK_BYTES, (f"the paper preset's checkpoints need about {PAPER_DISK_BYTES / 2**30:.0f} GiB "
                                     f"in {tmp_path}, which has {free / 2**30:.1f} GiB free; free some space")
    source = tmp_path / "meshes"
    shapes = {"sphere": trimesh.creation.icosphere(3, radius=0.6), "box": trimesh.creation.box((1.2, 0.8, 1.0)),
              "torus": trimesh.creation.torus(0.55, 0.25, major_sections=48, minor_sections=24),
              "cylinder": trimesh.creation.cylinder(radius=0.4, height=1.2, sections=48)}
    for name, mesh in shapes.items():
        (source / name).mkdir(parents=True)
        mesh.export(source / name / f"{name}.obj")
    data, vae, slt = tmp_path / "data", tmp_path / "vae", tmp_path / "slt"
    started = time.perf_counter()
    times = {}

    def run(name: str, *argv: str) -> str:
        t = time.perf_counter()
        assert cli_main(list(argv)) == 0, name
        times[name] = time.perf_counter() - t
        return capsys.readouterr().out

    run("dataset", "dataset", "meshes", str(source), "--out", str(data), "-r", "128", "--splits", "1,0,0",
        "--no-progress")
    run("pvae", "train", "vae", "--preset", "paper", "--data", str(data), "--out", str(vae), "--steps", "1",
        "--batch", "2", "--surface-tiles", "4", "--threads", "2", "--quiet")
    trained = run("slt", "train", "slt", "--preset", "paper", "--data", str(data), "--vae", str(vae / "pvae.pt"),
                  "--out", str(slt), "--steps", "1", "--batch", "1", "--threads", "2", "--quiet")
    assert "trained slt: 1 steps" in trained
    run("complete", "complete", str(source / "sphere" / "sphere.obj"), "--task", "half", "-o",
        str(tmp_path / "done.obj"), "--vae", str(vae / "pvae.pt"), "--checkpoint", str(slt / "slt.pt"),
        "--points", "2000")
    report = run("evaluate", "evaluate", "--vae", str(vae / "pvae.pt"), "--checkpoint", str(slt / "slt.pt"),
                 "--data", str(data), "--split", "train", "--tasks", "half", "--limit", "1", "--points", "2000",
                 "--no-baselines", "--json")
    elapsed = time.perf_counter() - started
    loaded = load_checkpoint(slt / "slt.pt", "slt")
    assert loaded.config.name == "paper" and loaded.config.resolution == 128
    assert sum(p.numel() for p in loaded.model.parameters()) > 5e8
    assert trimesh.load(tmp_path / "done.obj").vertices.shape[0] > 0 and "half" in report.lower()
    assert LossLog.read(slt / "memory.csv")[-1]["peak_rss_mb"] > 0
    print(", ".join(f"{name} {t:.0f} s" for name, t in times.items()), f"total {elapsed:.0f} s")
    assert elapsed < PAPER_E2E_BUDGET_S, times
