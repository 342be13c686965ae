"""A checkpoint that pickles code (a function, a class instance, ``os.system``) is refused unopened, never run.

Each file is what ``save_checkpoint`` writes, with one extra value that the weights-only unpickler does not allow.
The refusal must be one line that names the global, says that nothing was executed and what to do, and the code
in the file must not have run: the payloads would write a marker file if they were ever unpickled for real.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch

from poclab.errors import CheckpointError
from poclab.models.checkpoint import build_model, load_checkpoint, read_checkpoint, save_checkpoint
from conftest import small_config


def leave_marker(path: str) -> None:
    """What the booby-trapped payloads call when unpickled: proof that code in the file ran."""
    Path(path).write_text("ran")


class Trap:
    """Unpickles by calling :func:`leave_marker` (a module-level function of this test file)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return leave_marker, (self.marker,)


class ShellTrap:
    """Unpickles by calling ``os.system`` with a command that creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


class Settings:
    """A plain class whose instance is pickled by reference to the class (NEWOBJ of a global)."""

    def __init__(self):
        self.lr = 1e-3


def _payloads(marker: Path) -> dict[str, tuple[object, str]]:
    """name -> (value put into the checkpoint's ``extra``, the global the error must name)."""
    return {
        "function": (leave_marker, "leave_marker"),
        "class instance": (Settings(), "Settings"),
        "os.system reference": (os.system, f"{os.system.__module__}.system"),
        "reduce calling a function": (Trap(marker), "leave_marker"),
        "reduce calling os.system": (ShellTrap(marker), f"{os.system.__module__}.system"),
    }


@pytest.fixture(scope="module")
def checkpoint_payload(tmp_path_factory) -> dict:
    """The dict save_checkpoint writes for a small P-VAE, as read back (format header, config, weights, extra)."""
    config = small_config()
    path = save_checkpoint(tmp_path_factory.mktemp("ckpt") / "pvae.pt", build_model("pvae", config), config, "pvae",
                           step=3, extra={"note": "plain values only"})
    return read_checkpoint(path)


def _booby_trapped(payload: dict, value: object, path: Path, legacy: bool = False) -> Path:
    torch.save({**payload, "extra": {**payload["extra"], "hook": value}}, path,
               _use_new_zipfile_serialization=not legacy)
    return path


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy-format"])
@pytest.mark.parametrize("case", list(_payloads(Path("m"))))
def test_a_pickled_callable_or_foreign_global_is_refused_and_never_run(checkpoint_payload, tmp_path, case, legacy):
    marker = tmp_path / "code-ran.marker"
    value, name = _payloads(marker)[case]
    bad = _booby_trapped(checkpoint_payload, value, tmp_path / "bad.pt", legacy)
    loaders = [lambda: load_checkpoint(bad, "pvae"), lambda: read_checkpoint(bad)]
    if not legacy:  # torch maps only its zip format
        loaders.append(lambda: read_checkpoint(bad, mmap=True))
    for load in loaders:
        with pytest.raises(CheckpointError) as info:
            load()
        message = str(info.value)
        assert "\n" not in message and str(bad) in message
        assert "refused" in message and "outside the types" in message and name in message
        assert "nothing in it was executed" in message
        assert "sources you trust" in message and "`poclab export`" in message
        assert "truncated" not in message
    assert not marker.exists()


def test_plain_values_in_a_pickle_the_safe_loader_cannot_read_are_refused_too(checkpoint_payload, tmp_path):
    """Pickle protocol 4 (torch.save writes 2) uses opcodes the weights-only unpickler does not take."""
    bad = tmp_path / "protocol4.pt"
    torch.save(checkpoint_payload, bad, pickle_protocol=4)
    with pytest.raises(CheckpointError) as info:
        read_checkpoint(bad)
    message = str(info.value)
    assert "\n" not in message and "refused" in message and "does not read" in message
    assert "nothing in it was executed" in message and "`poclab export`" in message


def test_the_traps_do_run_code_when_unpickled_unsafely(checkpoint_payload, tmp_path):
    """The check above means something: unpickled without weights_only, the same file does call the function."""
    marker = tmp_path / "code-ran.marker"
    bad = _booby_trapped(checkpoint_payload, Trap(marker), tmp_path / "bad.pt")
    torch.load(bad, weights_only=False)
    assert marker.read_text() == "ran"


def test_a_plain_checkpoint_still_loads(checkpoint_payload, tmp_path):
    path = tmp_path / "good.pt"
    torch.save(checkpoint_payload, path)
    assert load_checkpoint(path, "pvae").extra == {"note": "plain values only"}


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy-format"])
def test_a_truncated_booby_trapped_file_reads_as_truncated(checkpoint_payload, tmp_path, legacy):
    """Cut before its pickle ends, a file is damaged, not refused (torch's message would name half a global)."""
    marker = tmp_path / "code-ran.marker"
    full = _booby_trapped(checkpoint_payload, Trap(marker), tmp_path / "full.pt", legacy).read_bytes()
    cut = full.find(b"leave_marker") + 4  # inside the GLOBAL's name
    bad = tmp_path / "bad.pt"
    # the legacy format keeps its pickles ahead of the weights: half of it still holds the whole global
    for size in (cut,) if legacy else (cut, len(full) // 2):
        bad.write_bytes(full[:size])
        with pytest.raises(CheckpointError, match="truncated or not a torch file") as info:
            read_checkpoint(bad)
        assert "refused" not in str(info.value)
    assert not marker.exists()


def test_a_bare_pickle_is_still_not_a_torch_file(tmp_path):
    marker = tmp_path / "code-ran.marker"
    bad = tmp_path / "pickle.pt"
    bad.write_bytes(pickle.dumps({"hook": Trap(marker)}))
    with pytest.raises(CheckpointError, match="truncated or not a torch file"):
        read_checkpoint(bad)
    assert not marker.exists()
