"""The graded exercises: every checker passes the right answer and names the typical wrong ones; ``poclab grade``
grades the solution notebooks as passed, the untouched student notebooks as failed, and refuses bad input in one
line (exit 2)."""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import nbformat
import numpy as np
import pytest
import torch

from poclab.cli import main
from poclab.geometry import metrics
from poclab.geometry.grid import cell_centers, grid_points
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.tile_sampling import normalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles, tile_coords, tiles_to_grid
from poclab.grading import EXERCISES, grade
from poclab.grading.runner import collect, exercises_in
from poclab.models.masks import apply_known_empty, task_mask
from poclab.models.positional import sinusoidal_encoding_3d
from poclab.models.slt import slt_loss as library_slt_loss

ROOT = Path(__file__).resolve().parent.parent
STUDENT = sorted((ROOT / "notebooks" / "exercises").glob("*.ipynb"))
SOLUTION = sorted((ROOT / "notebooks" / "solutions").glob("*.ipynb"))


# ---- right answers, built on the library (the solution notebooks hold first-principles ones) --------------------

def _nn(a, b):
    return metrics.nearest_neighbors(a, b)[0]


def random_mask(fraction, t, rng):
    mask = np.ones(t**3, dtype=bool)
    mask[rng.permutation(t**3)[: round(fraction * t**3)]] = False
    return mask


def mask_tokens(tokens, mask, mask_token):
    return torch.where(mask[..., None], mask_token, tokens)


def autodecoder_step(pvae, codes, target, lr, *, sign=-1.0, reduce="sum", clip=True, train=False, keep=False):
    pvae.train(train)
    for p in pvae.parameters():
        p.requires_grad_(False)
    c = codes.clone().requires_grad_(True)
    goal = pvae.clip(target) if clip else target
    per_tile = (pvae.decode(c) - goal).abs().flatten(start_dim=1).mean(dim=1)
    loss = per_tile.sum() if reduce == "sum" else per_tile.mean()
    (grad,) = torch.autograd.grad(loss, c)
    return (codes + sign * lr * grad).detach(), loss.item()


def marching_cubes(sdf, level):
    mesh = sdf_to_mesh(sdf, level)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def sphere_sdf(n, radius, centre):
    return (np.linalg.norm(grid_points(n) - np.asarray(centre), axis=1) - radius).reshape(n, n, n)


RIGHT = {
    "cell_centres": (cell_centers,),
    "tile_untile": (grid_to_tiles, tiles_to_grid),
    "tile_units": (normalize_grid_tiles,),
    "half_mask": (lambda t: task_mask("Half", t),),
    "oct_mask": (lambda t: task_mask("Oct", t),),
    "random_mask": (random_mask,),
    "known_empty": (apply_known_empty,),
    "iou": (metrics.iou,),
    "chamfer": (metrics.chamfer_l2,),
    "f_score": (metrics.f_score,),
    "hausdorff": (metrics.hausdorff, metrics.unidirectional_hausdorff),
    "normal_consistency": (metrics.normal_consistency,),
    "positional_encoding": (sinusoidal_encoding_3d,),
    "mask_tokens": (mask_tokens,),
    "slt_loss": (lambda p, t, m: library_slt_loss(p, t, m)[0],),
    "autodecoder_step": (autodecoder_step,),
    "sphere_sdf": (sphere_sdf,),
    "marching_cubes": (marching_cubes,),
}


def test_every_exercise_has_a_right_answer_here_and_a_notebook():
    assert set(RIGHT) == set(EXERCISES)
    assert len(EXERCISES) >= 12
    names = {p.stem for p in STUDENT}
    assert {e.notebook for e in EXERCISES.values()} == names
    assert [p.name for p in STUDENT] == [p.name for p in SOLUTION]


@pytest.mark.parametrize("name", sorted(RIGHT))
def test_the_right_answer_passes(name):
    result = grade(name, *RIGHT[name])
    assert result.passed, result.message
    assert result.line() == f"PASS {name}"


# ---- typical wrong answers and the words each gets ---------------------------------------------------------------

def _untile_reshape(tiles):
    n = round(len(tiles) ** (1 / 3)) * tiles.shape[-1]
    return tiles.reshape(n, n, n)


def _column_major_tiles(grid, p):
    t = grid.shape[0] // p
    return grid_to_tiles(grid, p).reshape(t, t, t, p, p, p).transpose(2, 1, 0, 3, 4, 5).reshape(-1, p, p, p)


def _halves(t):
    return tile_coords(t) >= t // 2


def _known_empty_leak(mask, tiles, region=None):
    flat = tiles.reshape(len(tiles), -1)
    return mask & ~((flat.min(1) > 0) | (flat.max(1) < 0))


def _known_empty_strict(mask, tiles, region=None):
    region = ~mask if region is None else region
    flat = tiles.reshape(len(tiles), -1)
    return mask & ~(region & ~((flat.min(1) < 0) & (flat.max(1) > 0)))


def _known_empty_inverted(mask, tiles, region=None):
    region = ~mask if region is None else region
    flat = tiles.reshape(len(tiles), -1)
    empty = (flat.min(1) > 0) | (flat.max(1) < 0)
    return mask | (region & empty)  # the known-empty tiles set to True


def _iou_le(a, b):
    return np.sum((a <= 0) & (b <= 0)) / max(np.sum((a <= 0) | (b <= 0)), 1)


def _iou_nan(a, b):
    return np.sum((a < 0) & (b < 0)) / np.sum((a < 0) | (b < 0))


def _chamfer(pred, gt, power=2, reduce=np.mean, scale=1000.0, both=True):
    one = reduce(_nn(pred, gt) ** power)
    return scale * (one + reduce(_nn(gt, pred) ** power) if both else one)


def _f_score(pred, gt, t, swap=False, arithmetic=False):
    p, r = np.mean(_nn(pred, gt) < t), np.mean(_nn(gt, pred) < t)
    if swap:
        p, r = r, p
    f = (p + r) / 2 if arithmetic else (0.0 if p + r == 0 else 2 * p * r / (p + r))
    return p, r, f


def _f_score_nan(pred, gt, t):
    p, r = np.mean(_nn(pred, gt) < t), np.mean(_nn(gt, pred) < t)
    return p, r, 2 * p * r / (p + r)


def _nc(pp, pn, gp, gn, absolute=True, reverse=False):
    if reverse:
        pp, pn, gp, gn = gp, gn, pp, pn
    idx = metrics.nearest_neighbors(pp, gp)[1]
    dots = np.einsum("ij,ij->i", pn, gn[idx])
    return float(np.mean(np.abs(dots) if absolute else dots))


def _encoding(coords, channels, cos_first=False, exponent=2.0, axes=(0, 1, 2), cut=True):
    c = 2 * math.ceil(channels / 6)
    w = 10000.0 ** (-exponent * np.arange(c // 2) / c)
    blocks = []
    for axis in axes:
        a = np.asarray(coords, dtype=np.float64)[:, axis, None] * w
        blocks += [np.cos(a), np.sin(a)] if cos_first else [np.sin(a), np.cos(a)]
    out = np.concatenate(blocks, axis=1)
    return out[:, :channels] if cut else out


def _slt_loss(pred, target, mask, swap=False, unweighted=False, nan=False):
    n = mask.shape[1]
    per = (pred - target).abs().mean(-1)
    w = mask.to(per.dtype)
    m = w.sum(1)
    lm = (per * w).sum(1) / (m if nan else m.clamp_min(1))
    lk = (per * (1 - w)).sum(1) / ((n - m) if nan else (n - m).clamp_min(1))
    a, b = m / n, (n - m) / n
    if swap:
        a, b = b, a
    if unweighted:
        a = b = 1.0
    return (a * lm + b * lk).mean()


def _sphere_xy(n, radius, centre):
    c = cell_centers(n)
    x, y, z = np.meshgrid(c, c, c)  # indexing="xy"
    return np.sqrt((x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (z - centre[2]) ** 2) - radius


def _marching_index_units(sdf, level):
    from skimage.measure import marching_cubes as skimage_mc
    vertices, faces, _, _ = skimage_mc(sdf, level)
    return vertices, faces


def _marching_minus_level(sdf, level):
    return marching_cubes(sdf, -level) if level else marching_cubes(sdf, level)


def _marching_inwards(sdf, level):
    vertices, faces = marching_cubes(sdf, level)
    return vertices, faces[:, ::-1]


WRONG = [
    ("cell_centres", (lambda n: np.linspace(-1, 1, n),), "faces -1 and 1"),
    ("cell_centres", (lambda n: -1 + 2 * np.arange(n) / n,), "lower corners"),
    ("cell_centres", (lambda n: (np.arange(n) + 0.5) / n,), "the cube is [-1, 1]"),
    ("tile_untile", (lambda g, p: g.reshape(-1, p, p, p), tiles_to_grid), "without moving its axes"),
    ("tile_untile", (_column_major_tiles, tiles_to_grid), "wrong token order"),
    ("tile_untile", (grid_to_tiles, _untile_reshape), "untile_grid reshapes the tiles"),
    ("tile_units", (lambda tiles, n: tiles / (2 / n),), "voxel size 2/N"),
    ("tile_units", (lambda tiles, n: tiles * (2 * tiles.shape[-1] / n),), "multiplied by the tile side"),
    ("tile_units", (lambda tiles, n: tiles / tiles.shape[-1],), "you divided by p;"),
    ("half_mask", (lambda t: ~task_mask("Half", t),), "inverted"),
    ("half_mask", (lambda t: _halves(t)[:, 0],), "cut along x"),
    ("half_mask", (lambda t: _halves(t)[:, 2],), "cut along z"),
    ("oct_mask", (lambda t: ~task_mask("Oct", t),), "inverted"),
    ("oct_mask", (lambda t: ~np.all(_halves(t) == [True, False, False], axis=1),), "high x, low y, low z"),
    ("oct_mask", (lambda t: ~np.all(_halves(t) == [True, True, True], axis=1),), "high x, high y, high z"),
    ("random_mask", (lambda f, t, rng: rng.random(t**3) >= f,), "coin flip"),
    ("random_mask", (lambda f, t, rng: ~random_mask(f, t, rng),), "hides"),
    ("random_mask", (lambda f, t, rng: random_mask(f, t, np.random.default_rng(0)),), "same for every generator"),
    ("random_mask", (lambda f, t, rng: random_mask(int(f * t**3) / t**3, t, rng),), "not int()"),
    ("known_empty", (lambda mask, tiles, region=None: mask,), "came back unchanged"),
    ("known_empty", (_known_empty_leak,), "outside the observed region"),
    ("known_empty", (_known_empty_strict,), "exactly 0 holds surface"),
    ("known_empty", (_known_empty_inverted,), "True means unknown"),
    ("iou", (lambda a, b: metrics.iou(-a, -b),), "outside sets"),
    ("iou", (_iou_le,), "exactly 0"),
    ("iou", (lambda a, b: np.sum((a < 0) & (b < 0)) / a.size,), "number of samples"),
    ("iou", (_iou_nan,), "their IoU is 1"),
    ("chamfer", (lambda p, g: _chamfer(p, g, power=1),), "plain distances"),
    ("chamfer", (lambda p, g: _chamfer(p, g, reduce=np.sum),), "summed the squared"),
    ("chamfer", (lambda p, g: _chamfer(p, g, scale=1.0),), "1000 times too small"),
    ("chamfer", (lambda p, g: _chamfer(p, g, both=False),), "one direction only"),
    ("f_score", (lambda p, g, t: _f_score(p, g, t, swap=True),), "swapped"),
    ("f_score", (lambda p, g, t: _f_score(p, g, t, arithmetic=True),), "harmonic mean"),
    ("f_score", (_f_score_nan,), "F1 is 0"),
    ("hausdorff", (lambda p, g: _nn(g, p).max(), metrics.unidirectional_hausdorff), "one direction only"),
    ("hausdorff", (lambda p, g: _nn(p, g).max(), metrics.unidirectional_hausdorff), "one direction only"),
    ("hausdorff", (lambda p, g: max(_nn(p, g).mean(), _nn(g, p).mean()), metrics.unidirectional_hausdorff),
     "averaged"),
    ("hausdorff", (metrics.hausdorff, lambda x, p: _nn(p, x).max()), "from the completion to the partial"),
    ("hausdorff", (metrics.hausdorff, lambda x, p: _nn(x, p).max()), "empty partial input"),
    ("normal_consistency", (lambda *a: _nc(*a, absolute=False),), "absolute value"),
    ("normal_consistency", (lambda *a: _nc(*a, reverse=True),), "NC goes from the prediction"),
    ("normal_consistency", (lambda pp, pn, gp, gn: np.abs(np.sum(pn * gn[: len(pn)], axis=1)).mean(),),
     "same index"),
    ("positional_encoding", (lambda c, ch: _encoding(c, ch, cos_first=True),), "sin first, then cos"),
    ("positional_encoding", (lambda c, ch: _encoding(c, ch, exponent=1.0),), "factor 2"),
    ("positional_encoding", (lambda c, ch: _encoding(c, ch, axes=(2, 1, 0)),), "(z, y, x)"),
    ("positional_encoding", (lambda c, ch: _encoding(c, ch, cut=False),), "cut the concatenated"),
    ("mask_tokens", (lambda tok, m, mt: torch.where(~m[..., None], mt, tok),), "replaced the given tokens"),
    ("mask_tokens", (lambda tok, m, mt: torch.where(m[..., None], 0.0, tok),), "not zeros"),
    ("mask_tokens", (lambda tok, m, mt: torch.where(m[..., None], mt.detach(), tok),), "gradients to mask_token"),
    ("mask_tokens", (lambda tok, m, mt: tok.masked_scatter_(m[..., None].expand_as(tok),
                                                            mt.detach().expand_as(tok)),), "in place"),
    ("slt_loss", (lambda p, t, m: _slt_loss(p, t, m, swap=True),), "alpha and beta are swapped"),
    ("slt_loss", (lambda p, t, m: _slt_loss(p, t, m, unweighted=True),), "without the weights"),
    ("slt_loss", (lambda p, t, m: _slt_loss(p, t, m, nan=True),), "NaN"),
    ("slt_loss", (lambda p, t, m: ((p - t) ** 2).mean(),), "not squared"),
    ("slt_loss", (lambda p, t, m: library_slt_loss(p, t, m)[0].item(),), "no gradient"),
    ("autodecoder_step", (lambda *a: autodecoder_step(*a, sign=1.0),), "uphill"),
    ("autodecoder_step", (lambda *a: autodecoder_step(*a, reduce="mean"),), "T times too small"),
    ("autodecoder_step", (lambda *a: autodecoder_step(*a, clip=False),), "pvae.clip"),
    ("autodecoder_step", (lambda *a: autodecoder_step(*a, train=True),), "training mode"),
    ("sphere_sdf", (lambda n, r, c: -sphere_sdf(n, r, c),), "positive inside"),
    ("sphere_sdf", (_sphere_xy,), "indexing='ij'"),
    ("sphere_sdf", (lambda n, r, c: (sphere_sdf(n, r, c) + r) ** 2 - r**2,), "not a distance"),
    ("marching_cubes", (_marching_index_units,), "grid-index units"),
    ("marching_cubes", (_marching_minus_level,), "level -0.08 set"),
    ("marching_cubes", (_marching_inwards,), "wound inwards"),
    ("marching_cubes", (lambda s, lv: (marching_cubes(s, lv)[0] - 1 / s.shape[0], marching_cubes(s, lv)[1]),),
     "half a voxel (1/N) low"),
]


@pytest.mark.parametrize("name, answers, words", WRONG, ids=[f"{w[0]}-{i}" for i, w in enumerate(WRONG)])
def test_a_typical_wrong_answer_fails_with_words_that_say_why(name, answers, words):
    result = grade(name, *answers)
    assert not result.passed
    assert words in result.message, result.message
    assert "\n" not in result.message and result.line().startswith(f"FAIL {name}: ")


def test_every_checker_is_tested_against_two_wrong_answers_at_least():
    counts = {name: sum(w[0] == name for w in WRONG) for name in EXERCISES}
    assert min(counts.values()) >= 2, counts


def test_a_stub_or_a_crash_is_one_line_without_a_traceback():
    def tile_grid(grid, p):
        raise NotImplementedError("fill in tile_grid")

    assert grade("tile_untile", tile_grid, tiles_to_grid).message == "not done yet: fill in tile_grid"

    def cell_centres(n):
        return np.arange(n)[n + 1]

    message = grade("cell_centres", cell_centres).message
    assert message.startswith("your code raised IndexError in cell_centres: index")
    assert grade("cell_centres", lambda n: None).message.endswith("forget the return statement?")
    assert "pass your function" in grade("cell_centres", cell_centers(4)).message
    assert "takes 2 answer(s)" in grade("tile_untile", grid_to_tiles).message
    assert "unknown exercise" in grade("no_such_exercise", cell_centers).message


def test_check_prints_one_line(capsys):
    from poclab.grading import check

    check("cell_centres", cell_centers)
    check("cell_centres", lambda n: np.linspace(-1, 1, n))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "PASS cell_centres" and lines[1].startswith("FAIL cell_centres: your samples include")


def test_collect_reads_results_and_explains_check_cells_that_raised():
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell('check("cell_centres", cell_centres)'),
                nbformat.v4.new_code_cell("check('iou', iou)\ncheck('chamfer', chamfer)")]
    nb.cells[0].outputs = [nbformat.v4.new_output("display_data", data={
        "text/plain": "PASS cell_centres",
        "application/vnd.poclab.grade+json": {"name": "cell_centres", "passed": True, "message": "pass"}})]
    nb.cells[1].outputs = [nbformat.v4.new_output("error", ename="NameError", evalue="name 'iou' is not defined",
                                                  traceback=[])]
    assert exercises_in(nb) == [("cell_centres", 0), ("iou", 1), ("chamfer", 1)]
    results = collect(nb, exercises_in(nb))
    assert [r.passed for r in results] == [True, False, False]
    assert "NameError: name 'iou' is not defined" in results[1].message


# ---- poclab grade -------------------------------------------------------------------------------------------------

def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("poclab: error: "), err
    return err


def test_grade_refuses_bad_input_in_one_line(tmp_path, capsys):
    assert main(["grade", str(tmp_path / "missing.ipynb")]) == 2
    assert "does not exist" in _one_line_error(capsys)
    assert main(["grade", str(tmp_path)]) == 2
    assert "is a directory" in _one_line_error(capsys)
    text = tmp_path / "notes.ipynb"
    text.write_text("these are not JSON")
    assert main(["grade", str(text)]) == 2
    assert "is not a Jupyter notebook" in _one_line_error(capsys)
    empty = tmp_path / "empty.ipynb"
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("x = 1")]
    nbformat.write(nb, empty)
    assert main(["grade", str(empty)]) == 2
    assert "holds no exercise" in _one_line_error(capsys)
    nb.cells.append(nbformat.v4.new_code_cell('check("cell_centres", None)'))
    nbformat.write(nb, empty)
    assert main(["grade", str(empty), "--kernel", "no-such-kernel"]) == 2
    assert "cannot start the Jupyter kernel 'no-such-kernel'" in _one_line_error(capsys)


def test_grade_json_has_the_documented_shape(tmp_path, capsys):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("import numpy as np\nfrom poclab.grading import check"),
                nbformat.v4.new_code_cell('check("cell_centres", lambda n: -1 + (2 * np.arange(n) + 1) / n)'),
                nbformat.v4.new_code_cell('check("half_mask", lambda t: np.zeros(t ** 3, bool))'),
                nbformat.v4.new_code_cell('check("iou", undefined_function)')]
    path = tmp_path / "mine.ipynb"
    nbformat.write(nb, path)
    assert main(["grade", str(path), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert list(report) == ["exercises"]
    assert [list(e) for e in report["exercises"]] == [["name", "passed", "message"]] * 3
    assert [(e["name"], e["passed"]) for e in report["exercises"]] == [
        ("cell_centres", True), ("half_mask", False), ("iou", False)]
    assert "NameError" in report["exercises"][2]["message"]


@pytest.mark.slow
@pytest.mark.parametrize("path", SOLUTION, ids=[p.stem for p in SOLUTION])
def test_grade_passes_every_solution(path, capsys):
    assert main(["grade", str(path)]) == 0, capsys.readouterr().out
    out = capsys.readouterr().out.splitlines()
    names = [e.name for e in EXERCISES.values() if e.notebook == path.stem]
    assert out[0].endswith(f"{len(names)} of {len(names)} exercises passed")
    assert [line.split()[1] for line in out[1:]] == names


@pytest.mark.slow
@pytest.mark.parametrize("path", STUDENT, ids=[p.stem for p in STUDENT])
def test_grade_fails_every_exercise_of_an_untouched_student_notebook(path, capsys):
    assert main(["grade", str(path), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)["exercises"]
    assert [e["name"] for e in report] == [e.name for e in EXERCISES.values() if e.notebook == path.stem]
    assert all(not e["passed"] and e["message"].startswith("not done yet: fill in ") for e in report), report
