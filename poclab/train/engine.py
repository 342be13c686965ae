"""The training loop shared by the P-VAE and the SLT: seeding, learning-rate schedule, loss log, checkpoints, DDP.

Reproducibility and resumption rest on one rule: everything random in step ``s`` is drawn from generators seeded by
``(seed, s, rank)`` (:func:`step_seed`), and the learning rate is a pure function of ``s``. A run resumed from the
checkpoint of step ``s`` therefore replays steps ``s, s+1, ...`` exactly as the uninterrupted run did, bit for bit
on CPU, without saving any generator state.

Scale-out uses plain ``torch.distributed``: launched by ``torchrun`` (which sets ``WORLD_SIZE``, ``RANK``,
``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``), :meth:`Distributed.from_env` joins the process group (NCCL on
GPUs, gloo on CPU), the model is wrapped in ``DistributedDataParallel`` and each rank takes its own share of every
global batch from a ``DistributedSampler``. Rank 0 alone writes the log and the checkpoints.

Beside the loss log, ``memory.csv`` records at every logged step the peak resident memory of the training processes
so far (:func:`memory_usage`, the largest over the ranks): ``peak_rss_mb``, which also counts the pages of any
memory-mapped file that a process has touched (shared with every process of the node; the SLT's steps read their
cache rows from the files instead, :func:`poclab.train.latent_cache.read_rows`), and ``private_mb``, the memory the
process holds for itself now (its anonymous pages). It is a file of its own so that the loss log of a run stays
the same, bit for bit, whatever the memory of the machine did.
"""

from __future__ import annotations

import csv
import math
import os
import resource
import sys
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
import torch.distributed as torch_dist
from torch.utils.data import DistributedSampler
from tqdm.auto import tqdm

from poclab.errors import ConfigError
from poclab.train.stop_request import StopRequest


def step_seed(seed: int, step: int, rank: int = 0) -> int:
    """A 63-bit seed for the random draws of one training step on one rank (independent streams per triple)."""
    return int(np.random.SeedSequence([int(seed), int(step), int(rank)]).generate_state(2, np.uint64)[0] >> 1)


def memory_usage() -> dict[str, float]:
    """This process's memory in MiB: ``peak_rss_mb``, its peak resident set (``VmHWM`` of ``/proc/self/status`` on
    Linux, else ``getrusage``'s ``ru_maxrss``, which on Linux would also count the process it was forked from), and
    on Linux ``private_mb``, its resident anonymous memory now (``RssAnon``: what it does not share through the
    page cache)."""
    usage = {}
    try:
        with open("/proc/self/status") as status:
            for line in status:
                name, _, value = line.partition(":")
                if name in ("VmHWM", "RssAnon"):  # in kB
                    usage["peak_rss_mb" if name == "VmHWM" else "private_mb"] = int(value.split()[0]) / 2**10
    except OSError:
        pass
    if "peak_rss_mb" not in usage:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
        usage = {"peak_rss_mb": peak / (2**20 if sys.platform == "darwin" else 2**10), **usage}
    return {key: usage[key] for key in ("peak_rss_mb", "private_mb") if key in usage}


def cosine_lr(step: int, base_lr: float, warmup: int, total: int, floor: float = 0.0) -> float:
    """Learning rate at ``step``: linear warm-up over ``warmup`` steps, then a cosine from ``base_lr`` to ``floor``."""
    if warmup > 0 and step < warmup:
        return base_lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (base_lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass(frozen=True)
class Distributed:
    """Where this process stands in a (possibly single-process) data-parallel run."""

    world_size: int = 1
    rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> "Distributed":
        """Join the process group when ``WORLD_SIZE`` > 1 (gloo on CPU, NCCL when CUDA is available)."""
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size <= 1:
            return cls(device=torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))
        rank = int(os.environ["RANK"])
        if torch.cuda.is_available():
            local_rank = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local_rank)
            device, backend = torch.device("cuda", local_rank), "nccl"
        else:
            device, backend = torch.device("cpu"), "gloo"
        if not torch_dist.is_initialized():
            torch_dist.init_process_group(backend=backend, rank=rank, world_size=world_size)
        return cls(world_size=world_size, rank=rank, device=device)

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """The module to train: ``model`` itself, or a DistributedDataParallel around it."""
        if self.world_size == 1:
            return model
        ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """The mean over ranks of a dict of floats (identity on one process); every rank must call it."""
        if self.world_size == 1 or not values:
            return values
        keys = list(values)  # the same insertion order on every rank
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=self.device)
        torch_dist.all_reduce(t)
        return {k: float(v) / self.world_size for k, v in zip(keys, t.tolist())}

    def max(self, values: dict[str, float]) -> dict[str, float]:
        """The largest value over ranks of a dict of floats (identity on one process); every rank must call it."""
        if self.world_size == 1 or not values:
            return values
        keys = list(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=self.device)
        torch_dist.all_reduce(t, op=torch_dist.ReduceOp.MAX)
        return {k: float(v) for k, v in zip(keys, t.tolist())}

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on at least one (so all ranks stop at the same step)."""
        if self.world_size == 1:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        torch_dist.all_reduce(t, op=torch_dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def sync_buffers(self, model: torch.nn.Module) -> None:
        """Copy rank 0's buffers (BatchNorm running statistics) to every rank, as DDP does before each forward."""
        if self.world_size == 1:
            return
        for buffer in model.buffers():
            torch_dist.broadcast(buffer, src=0)

    def barrier(self) -> None:
        if self.world_size > 1:
            torch_dist.barrier()


def step_batches(
    length: int, batch: int, seed: int, start_step: int, dist: Distributed, weights: np.ndarray | None = None
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(step, indices)`` forever from ``start_step``: this rank's share of each global batch of ``batch``.

    Epochs are shuffled by a ``DistributedSampler`` seeded with ``seed`` (``set_epoch`` per epoch), so the indices of
    step ``s`` depend on ``s`` alone and a resumed run sees the same data. With ``weights`` (one per item, >= 0) the
    epoch is a seeded weighted draw with replacement of ``length`` items instead, which is how far-field tiles are
    down-sampled.
    """
    per_rank = batch // dist.world_size
    if per_rank < 1 or per_rank * dist.world_size != batch:
        raise ConfigError(
            f"--batch {batch} must be a positive multiple of the number of processes ({dist.world_size}); "
            "pick a batch that the processes share evenly"
        )
    per_epoch = max(1, length // batch)
    sampler = DistributedSampler(
        range(length), num_replicas=dist.world_size, rank=dist.rank, shuffle=True, seed=seed, drop_last=True
    )
    probabilities = None if weights is None else np.asarray(weights, np.float64) / float(np.sum(weights))
    step = start_step
    while True:
        epoch = step // per_epoch
        sampler.set_epoch(epoch)
        order = np.fromiter(iter(sampler), dtype=np.int64)
        if probabilities is not None:
            draw = np.random.default_rng([seed, epoch]).choice(length, size=length, p=probabilities)
            order = draw[order]
        for position in range(step - epoch * per_epoch, per_epoch):
            yield step, order[position * per_rank : (position + 1) * per_rank]
            step += 1


class LossLog:
    """A CSV loss log, ``step,lr,<loss terms>...``, appended as training goes (rank 0 only). ``step`` is the 0-based
    index of the logged step, with that step's learning rate: the row of step 9 is written once 10 steps are done
    (a validation log such as the P-VAE's ``val.csv`` counts completed steps instead: its row 10 follows it).

    On resume from step ``s`` rows with step >= ``s`` are dropped first (they were written after the checkpoint the
    run resumes from), so the log of a resumed run equals the log of an uninterrupted one.
    """

    def __init__(self, path: Path, resume_step: int = 0):
        self.path = Path(path)
        self._fields: list[str] | None = None
        if resume_step > 0 and self.path.exists():
            with self.path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) < resume_step]
            self._rewrite(rows)
        elif self.path.exists():
            self.path.unlink()

    def _rewrite(self, rows: list[dict]) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            if rows:
                self._fields = list(rows[0].keys())
                writer = csv.DictWriter(f, fieldnames=self._fields)
                writer.writeheader()
                writer.writerows(rows)
        os.replace(tmp, self.path)

    def write(self, row: dict[str, float]) -> None:
        if self._fields is None:
            self._fields = list(row.keys())
            with self.path.open("w", newline="") as f:
                csv.DictWriter(f, fieldnames=self._fields).writeheader()
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self._fields, extrasaction="ignore").writerow(row)

    @staticmethod
    def read(path: Path) -> list[dict[str, float]]:
        """The rows of a log as floats (for tests, notebooks and plots)."""
        with Path(path).open(newline="") as f:
            return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


@dataclass(frozen=True)
class LoopConfig:
    """The schedule of one training run (steps count optimizer updates of one global batch)."""

    steps: int
    lr: float
    seed: int = 0
    warmup: int = 0
    lr_floor: float = 0.0
    log_every: int = 10
    checkpoint_every: int = 500
    max_minutes: float | None = None
    stop_at: int | None = None  # stop with a checkpoint after this many steps of the ``steps`` schedule
    grad_clip: float | None = 1.0

    @classmethod
    def from_settings(cls, settings) -> "LoopConfig":
        """The schedule of a run's settings (a dataclass such as VAETrainConfig): the fields both share."""
        return cls(**{f.name: getattr(settings, f.name) for f in fields(cls) if hasattr(settings, f.name)})


def with_preset_defaults(settings, defaults: dict[str, dict], preset: str):
    """``settings`` (a frozen dataclass of a trainer) with each field it leaves to the preset (``None``) taken from
    ``defaults[preset]``, or from ``defaults["paper"]`` for a configuration that is no preset."""
    given = defaults.get(preset, defaults["paper"])
    return replace(settings, **{key: value if getattr(settings, key) is None else getattr(settings, key)
                                for key, value in given.items()})


@dataclass(frozen=True)
class LoopResult:
    """How a run ended: the step reached, whether it completed all steps, the last logged losses, the model, and the
    training processes' peak memory at the last logged step (:func:`memory_usage`, in MiB; empty before one)."""

    step: int
    finished: bool
    last_logs: dict[str, float]
    model: torch.nn.Module
    memory: dict[str, float] = field(default_factory=dict)


def run_loop(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    loop: LoopConfig,
    batches: Iterator[tuple[int, np.ndarray]],
    loss_fn: Callable[[torch.nn.Module, int, np.ndarray], tuple[torch.Tensor, dict[str, float]]],
    save_fn: Callable[[int, bool], None],
    log: LossLog | None,
    dist: Distributed,
    start_step: int = 0,
    desc: str = "train",
    progress: bool = True,
    on_log: Callable[[dict[str, float]], None] | None = None,
) -> LoopResult:
    """Run optimizer steps ``start_step .. loop.steps - 1``.

    ``loss_fn(module, step, indices)`` returns the scalar loss of this rank's share of the batch and floats to log;
    ``module`` is the (possibly DDP-wrapped) model. ``save_fn(step, finished)`` writes a checkpoint holding ``step``
    completed steps; it is called on rank 0 every ``checkpoint_every`` steps, when ``max_minutes`` runs out, at
    ``stop_at`` (a run cut short at a fixed step, so that it can be reproduced and resumed exactly), on Ctrl-C or
    SIGTERM (:class:`~poclab.train.stop_request.StopRequest`: after the step in flight, and then the signal is
    raised again, e.g. as ``KeyboardInterrupt``), and at the end.
    ``on_log(row)`` receives every logged row (``step``, ``lr`` and the losses, as written to ``log``) on rank 0, e.g.
    to draw a live loss plot. Beside ``log``, ``memory.csv`` gets the step and :func:`memory_usage` (module docstring).
    """
    if loop.stop_at is not None and loop.stop_at <= start_step < loop.steps:
        return LoopResult(step=start_step, finished=False, last_logs={}, model=model)  # already there: no step more
    module = dist.wrap(model)
    module.train()
    started = time.monotonic()
    last_logs: dict[str, float] = {}
    memory: dict[str, float] = {}
    memory_log = LossLog(log.path.with_name("memory.csv"), resume_step=start_step) if log is not None else None
    step = start_step
    quiet = not (dist.is_main and progress)
    bar = tqdm(total=loop.steps, initial=start_step, desc=desc, disable=quiet, dynamic_ncols=True)
    # Ctrl-C or SIGTERM: the step in flight finishes and a checkpoint is written, then the signal goes on as usual
    # (leaving the block raises it again), so an interrupt loses no completed step.
    with StopRequest() as stop:
        try:
            for step, indices in batches:
                if step >= loop.steps:
                    break
                lr = cosine_lr(step, loop.lr, loop.warmup, loop.steps, loop.lr_floor)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                torch.manual_seed(step_seed(loop.seed, step, dist.rank))  # draws inside the model (dropout, sampling)
                loss, logs = loss_fn(module, step, indices)
                if not torch.isfinite(loss):
                    raise ConfigError(
                        f"loss became {loss.item()} at step {step}; lower the learning rate (--lr) and start a new run"
                    )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if loop.grad_clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), loop.grad_clip)
                optimizer.step()
                bar.update(1)
                done = step + 1
                if done % loop.log_every == 0 or done == loop.steps:
                    last_logs = dist.mean({"loss": float(loss.detach()), **logs})
                    memory = dist.max(memory_usage())
                    if memory_log is not None:
                        memory_log.write({"step": step, **memory})
                    if dist.is_main:
                        bar.set_postfix(loss=f"{last_logs['loss']:.4g}")
                        row = {"step": step, "lr": lr, **last_logs}
                        if log is not None:
                            log.write(row)
                        if on_log is not None:
                            on_log(row)
                out_of_time = loop.max_minutes is not None and (time.monotonic() - started) / 60.0 >= loop.max_minutes
                stop_here = loop.stop_at is not None and done >= loop.stop_at
                if (dist.any(out_of_time or stop.requested) or stop_here) and done < loop.steps:
                    dist.sync_buffers(model)
                    if dist.is_main:
                        save_fn(done, False)
                        if stop.requested:
                            bar.write(f"checkpoint written at step {done}; --resume continues from there")
                    dist.barrier()
                    return LoopResult(step=done, finished=False, last_logs=last_logs, model=model, memory=memory)
                if done % loop.checkpoint_every == 0 and done < loop.steps:
                    dist.sync_buffers(model)
                    if dist.is_main:
                        save_fn(done, False)
                    dist.barrier()
        finally:
            bar.close()
        dist.sync_buffers(model)
        if dist.is_main:
            save_fn(loop.steps, True)
        dist.barrier()
        if stop.requested:  # it came during the last step: the run is complete, so it ends as a finished run
            if dist.is_main:
                print("the signal came during the last step: the run finished and its weights are written",
                      file=sys.stderr)
            stop.cancel()
    return LoopResult(step=loop.steps, finished=True, last_logs=last_logs, model=model, memory=memory)
