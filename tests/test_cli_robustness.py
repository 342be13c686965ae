"""Mistakes a user makes on the command line, each refused in one line before any long work, never losing the work."""

from __future__ import annotations

import errno
import json
import pickle
import warnings

import numpy as np
import pytest
import torch

from completion_helpers import save_small_models, small_config
from conftest import sphere_sdf_grid
from poclab.atomic import atomic_write, check_writable, is_partial_write
from poclab.cli import main
from poclab.cli.common import format_json
from poclab.errors import CheckpointError
from poclab.models.checkpoint import build_model, load_checkpoint, read_checkpoint, save_checkpoint


@pytest.fixture
def small_run(tmp_path, synthetic_dataset):
    """A 2-shape data set at 32^3 and small untrained models: (data root, P-VAE path, SLT path)."""
    root = synthetic_dataset(2, 32, categories=("vase",), splits=(0.5, 0.0, 0.5))
    pvae, slt = save_small_models(tmp_path)
    return root, pvae, slt


def test_atomic_write_names_the_target_not_its_temporary_file(tmp_path):
    with pytest.raises(FileNotFoundError) as missing:
        atomic_write(tmp_path / "absent" / "out.json", lambda handle: handle.write(b"{}"))
    assert missing.value.filename == str(tmp_path / "absent" / "out.json") and ".tmp" not in str(missing.value)
    (tmp_path / "taken").mkdir()
    with pytest.raises(OSError) as directory:
        atomic_write(tmp_path / "taken", lambda handle: handle.write(b"{}"))
    assert directory.value.errno in (errno.EISDIR, errno.EEXIST, errno.ENOTEMPTY)
    assert directory.value.filename == str(tmp_path / "taken")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # no temporary file left


def test_atomic_write_keeps_the_error_of_a_file_the_writer_reads(tmp_path):
    def write(handle):
        (tmp_path / "source.bin").read_bytes()  # not the target: its own error, unchanged

    with pytest.raises(FileNotFoundError) as error:
        atomic_write(tmp_path / "out.bin", write)
    assert error.value.filename == str(tmp_path / "source.bin")


def test_the_temporary_file_of_a_write_in_progress_is_known_by_its_name(tmp_path):
    seen = {}

    def write(handle):  # what another process would find in the folder while this write is under way
        seen.update({p.name: is_partial_write(p) for p in tmp_path.iterdir()})
        handle.write(b"{}")

    atomic_write(tmp_path / "index.json", write)
    assert len(seen) == 1 and list(seen.values()) == [True]
    assert not any(is_partial_write(p) for p in tmp_path.iterdir())  # index.json itself, once in place
    for name in ("notes.tmp", ".tmp", ".hidden", "index.json", ".index.json"):
        assert not is_partial_write(tmp_path / name), name


def test_check_writable(tmp_path):
    assert check_writable(tmp_path / "r.json") == tmp_path / "r.json" and list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="directory .*deeper does not exist; create it first"):
        check_writable(tmp_path / "new" / "deeper" / "r.json")
    assert list(tmp_path.iterdir()) == []  # a mistyped folder is not made
    (tmp_path / "new").mkdir()
    with pytest.raises(IsADirectoryError, match="is a directory"):
        check_writable(tmp_path / "new")
    (tmp_path / "file.obj").write_text("")
    with pytest.raises(NotADirectoryError, match="a part of the folder path is a file"):
        check_writable(tmp_path / "file.obj" / "r.json")


def test_evaluate_refuses_an_unwritable_output_before_evaluating(small_run, tmp_path, capsys):
    root, pvae, slt = small_run
    (tmp_path / "box.obj").write_text("")
    code = main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--tasks", "half",
                 "--points", "300", "--no-baselines", "-o", str(tmp_path / "box.obj" / "eval.json")])
    err = capsys.readouterr().err
    assert code == 2 and "box.obj" in err and ".tmp" not in err and "evaluate:" not in err  # no progress bar ran
    assert err.count("\n") == 1
    code = main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--tasks", "half",
                 "--points", "300", "--no-baselines", "-o", str(tmp_path / "typo" / "eval.json")])
    err = capsys.readouterr().err
    assert code == 2 and "typo does not exist; create it first" in err and "evaluate:" not in err and "Errno" not in err
    assert err.count("\n") == 1 and not (tmp_path / "typo").exists()


def test_evaluate_task_list_mistakes(small_run, capsys):
    root, pvae, slt = small_run
    common = ["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--points", "300",
              "--no-baselines"]
    assert main([*common, "--tasks", "half,r50,half"]) == 2
    assert "--tasks names half more than once" in capsys.readouterr().err
    assert main([*common, "--tasks", " , "]) == 2
    assert "--tasks names no task" in capsys.readouterr().err
    assert main([*common, "--vae-only", "--slt-ad"]) == 2
    assert "--vae-only scores the P-VAE's reconstructions alone" in capsys.readouterr().err


def test_evaluate_without_training_shapes_says_which_rows_need_them(small_run, capsys):
    root, pvae, slt = small_run  # its two shapes are both in the test split
    common = ["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--tasks", "half",
              "--points", "300"]
    assert main(common) == 2
    err = capsys.readouterr().err
    assert "holds no shapes; the retrieval baseline needs them" in err and "--no-baselines" in err
    assert len(err.splitlines()) == 1
    assert main([*common, "--no-baselines"]) == 0


def test_neighbour_starts_without_training_shapes_say_which_option_to_change(small_run, tmp_path, capsys):
    root, pvae, slt = small_run  # no shape in its train split
    ball = tmp_path / "ball.npz"
    np.savez(ball, sdf=sphere_sdf_grid(32, 0.5).astype(np.float32))
    assert main(["complete", str(ball), "--task", "half", "--samples", "2", "--vae", str(pvae), "--checkpoint",
                 str(slt), "--neighbours", str(root), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "train split" in err
    assert "holds no shapes; neighbour starts start from them: name another --neighbours" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "out").exists()


def test_evaluate_prints_its_report_before_writing_it(small_run, tmp_path, capsys, monkeypatch):
    from poclab.cli import evaluate_cmd

    root, pvae, slt = small_run

    def full_disk(path, payload):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(evaluate_cmd, "_write_json_atomic", full_disk)
    code = main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--tasks", "half",
                 "--points", "300", "--no-baselines", "--json", "-o", str(tmp_path / "r.json")])
    out = capsys.readouterr()
    assert code == 2 and "No space left" in out.err
    assert json.loads(out.out)["rows"]  # the report reached stdout all the same


def test_points_are_checked_before_the_work(small_run, tmp_path, capsys, monkeypatch):
    from poclab.complete import refine

    root, pvae, slt = small_run
    shape = next((root / "shapes").glob("*.npz"))

    def no_refinement(*args, **kwargs):
        raise AssertionError("refined before checking --points")

    monkeypatch.setattr(refine, "refine_codes", no_refinement)
    assert main(["refine", str(shape), "--vae", str(pvae), "--steps", "2", "--points", "0",
                 "-o", str(tmp_path / "r.npz")]) == 2
    assert "--points" in capsys.readouterr().err
    assert main(["complete", str(shape), "--vae", str(pvae), "--checkpoint", str(slt), "--task", "half",
                 "--points", "-5", "-o", str(tmp_path / "c.obj")]) == 2
    assert "--points" in capsys.readouterr().err and not (tmp_path / "c.obj").exists()


def test_a_checkpoint_missing_a_weight_names_it(tmp_path):
    config = small_config()
    path = save_checkpoint(tmp_path / "slt.pt", build_model("slt", config), config, "slt")
    payload = read_checkpoint(path)
    del payload["model"]["up.bias"]
    payload["model"]["stray.weight"] = torch.zeros(1)
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"missing up\.bias; unexpected stray\.weight"):
        load_checkpoint(path, "slt")


def test_a_plain_pickle_is_refused_without_torchs_warning(tmp_path):
    path = tmp_path / "pickle.pt"
    path.write_bytes(pickle.dumps({"a": slice(1, 2)}))  # a pickle, not a torch zip file
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(CheckpointError, match="truncated or not a torch file"):
            read_checkpoint(path)
    assert [str(w.message) for w in caught] == []  # torch's own warning stays inside


def test_bench_sdf_refuses_model_flags(capsys):
    assert main(["bench", "sdf", "--checkpoint", "slt.pt"]) == 2
    assert "bench sdf times the SDF computation, which uses no model" in capsys.readouterr().err


def test_atomic_write_leaves_a_writers_own_error_alone(tmp_path):
    def write(handle):
        raise OSError("this format cannot hold that mesh")  # no error number: not the file system's

    with pytest.raises(OSError, match="^this format cannot hold that mesh$"):
        atomic_write(tmp_path / "out.obj", write)
    assert list(tmp_path.iterdir()) == []


def test_check_writable_names_the_target_when_the_folder_refuses(tmp_path, monkeypatch):
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "tmpabc"))

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    with pytest.raises(PermissionError) as error:
        check_writable(tmp_path / "eval.json")
    assert error.value.filename == str(tmp_path / "eval.json")


def test_version_is_the_package_version(capsys):
    import poclab

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"poclab {poclab.__version__}"


def test_format_json_parses_back_and_keeps_plain_lists_on_one_line():
    value = {"given": [0, 1, 2], "rows": [{"m": [1.5, None]}, {}], "empty": [], "nested": {"x": "y"},
             "inf": float("inf")}
    text = format_json(value)
    assert json.loads(text) == value
    assert '"given": [0, 1, 2]' in text and '"m": [1.5, null]' in text
