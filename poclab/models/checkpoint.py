"""Checkpoints of P-VAE and SLT models: one self-describing file that carries the model's config.

A checkpoint is a ``torch.save`` dict (loaded back with ``weights_only=True``, so opening one never runs code: a
file that pickles a function, a class instance or any other global outside torch's allow-list is refused with a
CheckpointError that names it)::

    format          "poclab-checkpoint"        tells our files from any other .pt file
    format_version  FORMAT_VERSION             files from a newer poclab are refused, not misread
    kind            "pvae" | "slt" | "sampler" (the flow sampler of poclab.models.sampler)
    preset, resolution, tile_size              copied out of the config for quick checks
    config          the ModelConfig as a plain dict
    step            optimizer steps done when it was written
    model           the state dict (BatchNorm buffers included)
    optimizer       the optimizer's state dict, or None (shipped weights leave it out)
    extra           a dict of plain values (training config, data set identity, P-VAE hash, the SLT's lineage of
                    earlier training stages when it was fine-tuned with --init, ...)

Files are written atomically (a temporary file in the same directory, then ``os.replace``), so a crash while saving
leaves the previous checkpoint intact. Every way a file can be wrong raises :class:`~poclab.errors.CheckpointError`
with a message that says what to do.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import pickletools
import re
import warnings
import zipfile
from _compat_pickle import IMPORT_MAPPING, NAME_MAPPING
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from poclab.atomic import atomic_write
from poclab.errors import CheckpointError
from poclab.models.config import ModelConfig

FORMAT = "poclab-checkpoint"
FORMAT_VERSION = 1
KINDS = ("pvae", "slt", "sampler")
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the model (built from its config, in eval mode) and what came with it."""

    model: torch.nn.Module
    config: ModelConfig
    kind: str
    step: int
    path: Path
    optimizer_state: dict | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def default_checkpoint(kind: str) -> Path:
    """Path of the tiny model shipped inside the package: ``poclab/weights/tiny_<kind>.pt``."""
    _check_kind(kind)
    return WEIGHTS_DIR / f"tiny_{kind}.pt"


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (names caches of latents computed with a given P-VAE)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def build_model(kind: str, config: ModelConfig) -> torch.nn.Module:
    """A freshly initialised model of ``kind`` for ``config``."""
    _check_kind(kind)
    if kind == "pvae":
        from poclab.models.pvae import PVAE

        return PVAE(config.vae)
    if kind == "sampler":
        from poclab.models.sampler import FlowSampler

        return FlowSampler(config.slt)
    from poclab.models.slt import SLT

    return SLT(config.slt)


def save_checkpoint(
    path: str | os.PathLike,
    model: torch.nn.Module,
    config: ModelConfig,
    kind: str,
    step: int = 0,
    optimizer_state: dict | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically; returns its path. ``model`` may be wrapped in DistributedDataParallel."""
    _check_kind(kind)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = getattr(model, "module", model)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "preset": config.name,
        "resolution": int(config.resolution),
        "tile_size": int(config.tile_size),
        "config": config.to_dict(),
        "step": int(step),
        "model": {k: v.detach().cpu() for k, v in module.state_dict().items()},
        "optimizer": optimizer_state,
        "extra": dict(extra or {}),
    }
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def read_checkpoint(path: str | os.PathLike, mmap: bool = False) -> dict[str, Any]:
    """The raw payload of a checkpoint file after format checks (no model is built). ``mmap`` maps the tensors
    from the file instead of reading them, for a caller that only wants the metadata of a large checkpoint."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory; give the .pt file in it (e.g. {path / 'slt.pt'})")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; train one with `poclab train` or pass another path")
    try:
        with warnings.catch_warnings():  # torch warns about what its safe unpickler refuses: the error below says it
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError... for damaged files
        refused = _refused_content(path, exc)
        if refused is not None:
            raise CheckpointError(
                f"checkpoint {path} was refused: {refused}; it was not loaded and nothing in it was executed. Only "
                "load checkpoints from sources you trust, and have a trusted one re-exported with `poclab export`, "
                "which writes tensors and plain values only"
            ) from None
        raise CheckpointError(
            f"checkpoint {path} is truncated or not a torch file ({type(exc).__name__}); "
            "copy or export it again (`poclab export`), or train it again"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a poclab checkpoint (no '{FORMAT}' header); pass a file saved by poclab")
    version = payload.get("format_version")
    # only a newer version is worth upgrading for: '1', True or 0 were never written by any poclab
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise CheckpointError(
            f"checkpoint {path} has the format version {version!r}, which no poclab writes; it is damaged or not a "
            "poclab checkpoint: pass a file saved by poclab"
        )
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {version!r}, this poclab reads up to {FORMAT_VERSION}; "
            "upgrade poclab"
        )
    missing = [k for k in ("kind", "config", "model", "step") if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {', '.join(missing)}; it is damaged, save it again")
    problem = _payload_problem(payload)
    if problem:
        raise CheckpointError(f"checkpoint {path} is damaged ({problem}); save it again or pass another file")
    return payload


# What torch's weights-only unpickler says when it meets a global it will not import; the name is the first group.
_REFUSED_GLOBAL = (re.compile(r"GLOBAL (\S+) was not an allowed global"),
                   re.compile(r"unsupported GLOBAL (\S+) whose module"))
_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING", "STRING"}
_MAX_NAMED = 3


def _refused_content(path: Path, exc: Exception) -> str | None:
    """What in a torch file made the weights-only load refuse it (the globals it names, or else torch's reason), or
    None when the failure is not such a refusal: a truncated or damaged file, or no torch file at all.

    torch's message alone cannot tell the two apart (a pickle cut off inside a GLOBAL reads as a global with a
    half name), so the file's pickle is disassembled with :mod:`pickletools`, which reads opcodes and imports or
    calls nothing: only a pickle that reads to its end is a refusal, and the globals it names are listed.
    """
    if not isinstance(exc, pickle.UnpicklingError) or "Weights only load failed" not in str(exc):
        return None
    try:
        found = _pickled_globals(path)
    except Exception:  # cut short or damaged: pickletools could not read it to its STOP
        return None
    if found is None:
        return None
    allowed = _allowed_globals()
    names = sorted(found - allowed) if allowed else []
    if not names:
        names = [m.group(1) for pattern in _REFUSED_GLOBAL for m in [pattern.search(str(exc))] if m]
    if names:
        shown = ", ".join(names[:_MAX_NAMED]) + (f" and {len(names) - _MAX_NAMED} more" if len(names) > _MAX_NAMED
                                                 else "")
        return (f"it holds a pickled object or global outside the types a safe (weights-only) load allows "
                f"(global{'s' if len(names) > 1 else ''} {shown})")
    return f"it holds pickled data that a safe (weights-only) load does not read (torch: {_torch_reason(str(exc))})"


def _pickled_globals(path: Path) -> set[str] | None:
    """The ``module.name`` of every global the torch file's pickle refers to, read without unpickling; None when the
    file is no torch file (neither torch's zip format nor its legacy one, e.g. a bare pickle). Raises when a pickle
    ends early."""
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            records = [n for n in archive.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
            if not records:
                return None
            return _globals_in(io.BytesIO(archive.read(records[0])), pickles=1)
    with open(path, "rb") as handle:  # legacy format: magic number, protocol, system info, object, storage keys
        magic = [arg for op, arg, _ in pickletools.genops(handle) if op.name in ("LONG1", "LONG4", "INT")]
        if magic != [torch.serialization.MAGIC_NUMBER]:
            return None
        return _globals_in(handle, pickles=4)


def _globals_in(stream, pickles: int) -> set[str]:
    """Globals named by the next ``pickles`` pickles of ``stream`` (GLOBAL and STACK_GLOBAL, whose two strings are
    followed through the memo); pickletools raises ValueError on a pickle that stops before its STOP opcode."""
    found: set[str] = set()
    for _ in range(pickles):
        pushed: list[Any] = []  # the strings pushed so far (None for anything else): STACK_GLOBAL takes two
        memo: dict[int, Any] = {}
        for op, arg, _ in pickletools.genops(stream):
            if op.name == "GLOBAL":
                module, _, name = str(arg).partition(" ")
                # protocol 2 (torch.save's) spells Python 2 names, as torch's unpickler does: __builtin__.set
                module, name = NAME_MAPPING.get((module, name), (IMPORT_MAPPING.get(module, module), name))
                found.add(f"{module}.{name}")
            elif op.name == "STACK_GLOBAL":
                module, name = pushed[-2:] if len(pushed) >= 2 else (None, None)
                if isinstance(module, str) and isinstance(name, str):  # else torch's message names it
                    found.add(f"{module}.{name}")
            elif op.name in _STRING_OPS:
                pushed.append(arg.decode("latin-1") if isinstance(arg, bytes) else arg)
                continue
            elif op.name in ("BINPUT", "LONG_BINPUT", "PUT", "MEMOIZE"):
                memo[len(memo) if op.name == "MEMOIZE" else arg] = pushed[-1] if pushed else None
                continue
            elif op.name in ("BINGET", "LONG_BINGET", "GET"):
                pushed.append(memo.get(arg))
                continue
            pushed.append(None)
    return found


def _allowed_globals() -> set[str]:
    """Names of the globals torch's weights-only unpickler imports (its defaults and any added with
    ``torch.serialization.add_safe_globals``); empty if this torch keeps them elsewhere."""
    try:
        from torch import _weights_only_unpickler as unpickler

        return set(unpickler._get_allowed_globals()) | set(unpickler._get_user_allowed_globals())
    except Exception:  # a private table: without it the names come from torch's message
        return set()


def _torch_reason(message: str) -> str:
    """The last line of torch's weights-only message that says what it met (not its advice or its docs link)."""
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", line).strip() for line in message.splitlines()]
    lines = [line for line in lines if line and not line.startswith("Check the documentation")]
    reason = lines[-1].removeprefix("WeightsUnpickler error:").strip() if lines else "unsupported pickle content"
    return reason[:160]


def _payload_problem(payload: dict[str, Any]) -> str | None:
    """What is wrong with the fields that readers use (the loaders, ``RunDir``'s resume, export), or None.

    Checked once here so that a damaged or hand-made file fails with one CheckpointError rather than a TypeError
    from ``int(step)``, ``load_state_dict`` or ``dict(extra)`` deep inside a command.
    """
    if not isinstance(payload["kind"], str) or payload["kind"] not in KINDS:
        return f"kind {payload['kind']!r} is none of {', '.join(KINDS)}"
    step = payload["step"]
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        return f"step {step!r} is not a count of optimizer steps"
    if not isinstance(payload["config"], dict):
        return f"config is a {type(payload['config']).__name__}, not a mapping"
    model = payload["model"]
    if not isinstance(model, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in model.items()):
        return "model is not a state dict of named tensors"
    if payload.get("optimizer") is not None and not isinstance(payload["optimizer"], dict):
        return f"optimizer is a {type(payload['optimizer']).__name__}, not an optimizer state dict"
    if "extra" in payload and not isinstance(payload["extra"], dict):
        return f"extra is a {type(payload['extra']).__name__}, not a mapping"
    return None


def load_checkpoint(
    path: str | os.PathLike,
    kind: str,
    expect_preset: str | None = None,
    expect_resolution: int | None = None,
) -> Checkpoint:
    """Load a checkpoint of ``kind`` and rebuild its model (in eval mode, on the CPU).

    Raises CheckpointError when the file is missing, truncated, foreign, of the other kind, of a newer format, or was
    trained for another preset (``expect_preset``) or grid resolution (``expect_resolution``).
    """
    _check_kind(kind)
    payload = read_checkpoint(path)
    if payload["kind"] != kind:
        raise CheckpointError(
            f"{path} holds a {payload['kind']} checkpoint but a {kind} one is needed; pass the {kind} checkpoint"
        )
    if expect_preset is not None and payload.get("preset") != expect_preset:
        raise CheckpointError(
            f"{path} was trained for preset {payload.get('preset')!r}, not {expect_preset!r}; "
            f"use a checkpoint of preset {expect_preset!r} or switch the preset"
        )
    if expect_resolution is not None and payload.get("resolution") != int(expect_resolution):
        raise CheckpointError(
            f"{path} was trained at resolution {payload.get('resolution')}^3, not {expect_resolution}^3; "
            "use a checkpoint trained at that resolution"
        )
    try:
        config = ModelConfig.from_dict(payload["config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path} carries an unreadable config ({exc}); it is damaged") from None
    model = build_model(kind, config)
    try:
        result = model.load_state_dict(payload["model"], strict=False)
    except RuntimeError as exc:  # shapes that differ: torch's message names them from its second line on
        lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0]
        raise CheckpointError(f"weights in {path} do not fit a {kind} of its own config ({detail})") from None
    if result.missing_keys or result.unexpected_keys:
        detail = "; ".join(f"{what} {', '.join(keys[:2])}{' ...' if len(keys) > 2 else ''}" for what, keys in
                           (("missing", result.missing_keys), ("unexpected", result.unexpected_keys)) if keys)
        raise CheckpointError(f"weights in {path} do not fit a {kind} of its own config ({detail}); it is damaged "
                              "or was saved by other code")
    model.eval()
    return Checkpoint(
        model=model,
        config=config,
        kind=kind,
        step=int(payload["step"]),
        path=Path(path),
        optimizer_state=payload.get("optimizer"),
        extra=dict(payload.get("extra") or {}),
    )


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise CheckpointError(f"unknown checkpoint kind {kind!r}; use one of {', '.join(KINDS)}")
