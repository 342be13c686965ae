"""A training run's directory: where its checkpoints go, and the checks that make ``--resume`` safe.

``checkpoint.pt`` holds the model, the optimizer state and the run's settings; it is rewritten atomically as the
run goes. When every step is done, ``<kind>.pt`` gets the weights alone (no optimizer state), the file to ship or to
pass to the next stage. A run only resumes with the model config and the training settings it was started with,
except for the settings listed in :data:`RESUMABLE_CHANGES` (a longer run, another time limit). A setting that the
saved run does not record (it was saved before the setting existed) reads as the setting's default, which is what
the run did then: one rule instead of a special case per setting.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from poclab.errors import CheckpointError, ConfigError
from poclab.models.checkpoint import read_checkpoint, save_checkpoint
from poclab.models.config import ModelConfig

CHECKPOINT_NAME = "checkpoint.pt"
RESUMABLE_CHANGES = frozenset({"steps", "max_minutes", "stop_at", "log_every", "checkpoint_every", "val_shapes"})
# What a run learns from, recorded in its ``extra``: a resume must read the same (another P-VAE's latents or another
# data set would be trained on silently). A key that either side lacks (an older checkpoint) is not compared.
IDENTITY_KEYS = {
    "pvae_sha256": "the P-VAE (--vae)",
    "train_data_sha256": "the training shapes (--data)",
    "init_sha256": "the --init checkpoint",
    "targets": "the targets (--targets)",
}
# Both trainers say this before they make a run directory, so that a run that cannot start leaves none behind.
NO_TRAINING_SHAPES = ("the data set's train split holds no shapes; build one that has some "
                      "(`poclab dataset synthetic --out DIR --count N`, or --splits with a train share above 0)")


def recorded_settings(run_dir: str | os.PathLike) -> dict[str, Any]:
    """The training settings recorded in ``run_dir``'s checkpoint ({} when it has none yet): what a ``--resume``
    continues, e.g. the run's own ``steps`` where the command line gives none."""
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.is_file():
        return {}
    # memory-mapped: a paper-size checkpoint is gigabytes, and only its settings are read here
    return dict(read_checkpoint(path, mmap=True).get("extra", {}).get("train", {}))


class RunDir:
    """The directory of one run of ``kind`` ("pvae" or "slt"), opened fresh or for ``resume``."""

    def __init__(
        self,
        path: str | os.PathLike,
        kind: str,
        model_config: ModelConfig,
        settings: dict[str, Any],
        resume: bool,
        extra: dict[str, Any] | None = None,
        create: bool = True,
        defaults: dict[str, Any] | None = None,
    ):
        """``settings`` are the run's training settings (a dataclass's ``asdict``) and ``defaults`` the same
        dataclass's defaults, which a resumed run's missing settings read as."""
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise CheckpointError(f"--out {self.path} is a file, not a run directory; pick another --out")
        self.kind = kind
        self.model_config = model_config
        self.settings = dict(settings)
        self.extra = dict(extra or {})
        self.defaults = dict(defaults or {})
        self.checkpoint_path = self.path / CHECKPOINT_NAME
        self._payload: dict[str, Any] | None = None
        exists = self.checkpoint_path.is_file()
        if resume and not exists:
            raise CheckpointError(f"nothing to resume: {self.checkpoint_path} does not exist; drop --resume to start")
        if not resume and exists:
            raise CheckpointError(
                f"{self.path} already holds a run ({CHECKPOINT_NAME}); "
                "pass --resume to continue it or pick another --out"
            )
        if resume:
            self._payload = self._compatible(read_checkpoint(self.checkpoint_path))
        if create:  # create=False only checks: the trainers do that before loading a data set (minutes to hours)
            self.path.mkdir(parents=True, exist_ok=True)

    def _compatible(self, payload: dict[str, Any]) -> dict[str, Any]:
        where = self.checkpoint_path
        if payload["kind"] != self.kind:
            raise CheckpointError(f"{where} is a {payload['kind']} run, not a {self.kind} one; pick the right --out")
        if payload.get("optimizer") is None:
            # a fresh optimizer would go on from these weights with other updates than the uninterrupted run's
            raise CheckpointError(
                f"{where} holds weights only (e.g. written by poclab export); it cannot be resumed exactly: "
                "put the run's own checkpoint back, or start a new run (another --out, or --init for an SLT)"
            )
        differences = config_differences(with_defaults(payload["config"]), self.model_config.to_dict(), self.kind)
        if differences:
            raise CheckpointError(
                f"{where} was trained with another configuration of preset {payload.get('preset')!r} "
                f"({', '.join(differences)}); resume with the preset (and poclab version) it was started with"
            )
        saved = {**self.defaults, **payload.get("extra", {}).get("train", {})}  # missing settings: their defaults
        changed = sorted(k for k in set(saved) | set(self.settings) if saved.get(k) != self.settings.get(k))
        fixed = [k for k in changed if k not in RESUMABLE_CHANGES]
        if fixed:
            diff = ", ".join(f"{k}: {saved.get(k)!r} -> {self.settings.get(k)!r}" for k in fixed)
            raise CheckpointError(f"cannot resume {where} with other settings ({diff}); rerun with the original ones")
        saved_extra = payload.get("extra", {})
        other = [what for key, what in IDENTITY_KEYS.items()
                 if saved_extra.get(key) is not None and self.extra.get(key) is not None
                 and saved_extra[key] != self.extra[key]]
        if other:
            raise CheckpointError(f"cannot resume {where} from other inputs ({', '.join(other)} differ from the "
                                  "run's); pass the ones it was started with, or pick another --out")
        return payload

    def restore(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> int:
        """Load the saved weights and optimizer state (when resuming); returns the step to start from."""
        if self._payload is None:
            return 0
        model.load_state_dict(self._payload["model"])
        optimizer.load_state_dict(self._payload["optimizer"])  # _compatible made sure it is there
        return int(self._payload["step"])

    def save(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer, step: int, finished: bool) -> None:
        """Write ``checkpoint.pt`` (and ``<kind>.pt`` once ``finished``)."""
        extra = {**self.extra, "train": self.settings, "finished": finished}
        save_checkpoint(
            self.checkpoint_path, model, self.model_config, self.kind, step, optimizer.state_dict(), extra
        )
        if finished:
            save_checkpoint(self.final_path, model, self.model_config, self.kind, step, None, extra)

    @property
    def final_path(self) -> Path:
        return self.path / f"{self.kind}.pt"


def with_defaults(config: dict[str, Any]) -> dict[str, Any]:
    """A saved ``ModelConfig.to_dict()`` form with the fields added since it was saved at their defaults (which is
    what they were then), so that a run started before a field existed still resumes; as saved if it does not
    parse."""
    try:
        return ModelConfig.from_dict(config).to_dict()
    except ConfigError:  # a foreign or damaged record: compared as it is, and its differences named
        return config


def config_differences(saved: dict[str, Any], current: dict[str, Any], kind: str) -> list[str]:
    """``"section.field: saved -> current"`` for every field of two ``ModelConfig.to_dict()`` forms that differs.

    A P-VAE run ignores the ``slt`` section: the transformer's settings do not touch the P-VAE's training.
    """
    def flat(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in config.items():
            if isinstance(value, dict):
                out.update(flat(value, f"{prefix}{key}."))
            else:
                out[f"{prefix}{key}"] = value
        return out

    a, b = flat(saved), flat(current)
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if kind == "pvae":
        keys = [k for k in keys if not k.startswith("slt.")]
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys]


def portable_settings(settings: dict) -> dict:
    """A run's training settings with the ``init`` path (if any) reduced to its file name, for records that travel
    with the weights (exports, lineages) rather than name the trainer's directories."""
    if not settings.get("init"):
        return dict(settings)
    return {**settings, "init": Path(settings["init"]).name}
