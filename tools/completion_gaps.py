"""Where the SLT's completions fall short, tile by tile, and what fixing only that would buy (an oracle bound).

For every shape of a split and every task, with the shipped (or given) models and the masks of ``poclab evaluate``:

- counts the unknown tiles that hold ground-truth surface and that the completion leaves empty ("vanished"),
  separately for thin ones (the deepest inside sample above -THIN, under 2/3 of a voxel at 64^3), and the unknown
  tiles without ground-truth surface that the completion fills ("spurious");
- scores the completion as it is, and an oracle that pastes the ground truth's SDF into the vanished tiles only:
  F1 and CD as ``poclab evaluate`` reports them (means over categories of per-category means).

The oracle is not a method (it reads the answer); it measures how much of the gap to a baseline the vanished tiles
explain. ``--worst N`` also lists, per task, the N shapes with the largest CD and where their CD comes from: its two
directions (completion -> ground truth, which spurious parts raise; ground truth -> completion, which missing parts
raise) and the tiles that hold most of it, each labelled ``given``, ``vanished``, ``spurious`` or ``surface``
(unknown, surface in both). Completion points in a ``given`` tile lie on a seam: where unknown tiles' surface meets
a given tile's face, marching cubes closes it up to half a voxel into the given tile. A mean CD over 64 shapes is
often set by a few of them.

``--rescue [DIR]`` completes with the surface rescue (:mod:`poclab.experiments.surface_rescue`, exemplars from the
train split of DIR, default the embedded set) and also says what the rescued tiles hold: how many hold surface in
the ground truth, and of those, how many samples inside (SDF < 0) the completion has against the ground truth. The
model card quotes this script's output:

    python tools/completion_gaps.py --tasks half,oct,r25,r50,r75 --split test
    python tools/completion_gaps.py --tasks oct,r75 --split test --worst 5
    python tools/completion_gaps.py --tasks oct --split test --rescue ~/.cache/poclab/shapes-r64-s0-n6144
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from poclab.data.dataset import ensure_dataset, open_split
from poclab.geometry.chamfer_by_tile import chamfer_by_tile
from poclab.geometry.metrics import MetricConfig, compute_metrics
from poclab.geometry.tiles import grid_to_tiles, replace_tiles
from poclab.models.masks import surface_tiles, task_mask
from poclab.complete.completer import Completer
from poclab.evaluate.evaluation import mask_seed
from poclab.complete.shape_input import surface_mesh
from poclab.experiments.surface_rescue import RescueCompleter, SurfaceRescue

THIN = 0.02  # cube units: 2/3 of a voxel at 64^3


def tile_labels(mask: np.ndarray, truth: np.ndarray, ours: np.ndarray) -> np.ndarray:
    """(T^3,) label of each tile: given, vanished, spurious, surface (unknown, surface in both) or empty."""
    labels = np.full(mask.shape, "empty", dtype=object)
    labels[mask & truth & ours] = "surface"
    labels[mask & truth & ~ours] = "vanished"
    labels[mask & ~truth & ours] = "spurious"
    labels[~mask] = "given"
    return labels


def worst_lines(task: str, found: list, count: int, n_shapes: int) -> list[str]:
    """Lines describing the ``count`` largest CDs of ``found`` ((cd, id, to_truth, to_ours, labels) per shape)."""
    lines = [f"{task}: the {count} largest CDs of {n_shapes} (a shape adds CD / {n_shapes} to the mean when "
             "every category has the same number of shapes)"]
    for cd, shape_id, to_truth, to_ours, labels in sorted(found, key=lambda item: -item[0])[:count]:
        lines.append(f"  {shape_id}  CD {cd:.3f} = {to_truth.sum():.3f} (completion -> truth) + "
                     f"{to_ours.sum():.3f} (truth -> completion)")
        for name, part in (("completion -> truth", to_truth), ("truth -> completion", to_ours)):
            top = [k for k in np.argsort(-part)[:4] if part[k] > 0.05 * cd]
            lines.append(f"    {name}: " + (", ".join(f"tile {k} {labels[k]} {part[k]:.3f}" for k in top) or "-"))
    return lines


def task_gaps(completer: Completer, records, task: str, points: int, seed: int,
              by_tile: bool = False) -> tuple[dict[str, float], list]:
    """The table row of ``task``, and with ``by_tile`` each shape's CD split by tile (for :func:`worst_lines`)."""
    p, t = completer.config.tile_size, completer.config.n_tokens
    found, rescued_inside = [], []  # rescued_inside: (completion, truth) inside samples of rescued surface tiles
    counts = collections.Counter()
    scores = {"as is": collections.defaultdict(list), "oracle": collections.defaultdict(list)}
    config = MetricConfig(points=points, seed=seed)
    for i, record in enumerate(tqdm(records, desc=task, unit="shape")):
        mask = np.asarray(task_mask(task, completer.tiles_per_axis, mask_seed(seed, i))).reshape(-1)
        result = completer.complete(record.sdf, mask)
        completed = result.sdf
        truth_tiles = grid_to_tiles(record.sdf, p)
        ours_tiles = grid_to_tiles(completed, p)
        truth, ours = surface_tiles(truth_tiles), surface_tiles(ours_tiles)
        thin = truth_tiles.reshape(t, -1).min(axis=1) > -THIN
        vanished = mask & truth & ~ours
        counts.update(surface=int((mask & truth).sum()), vanished=int(vanished.sum()),
                      thin=int((mask & truth & thin).sum()), thin_vanished=int((vanished & thin).sum()),
                      empty=int((mask & ~truth).sum()), spurious=int((mask & ~truth & ours).sum()))
        for k in getattr(result, "rescued", ()):
            counts.update(rescued=1, rescued_empty=int(not truth[k]))
            if truth[k]:
                rescued_inside.append((int((ours_tiles[k] < 0).sum()), int((truth_tiles[k] < 0).sum())))
        fixed_tiles = ours_tiles.copy()
        fixed_tiles[vanished] = truth_tiles[vanished]
        fixed = replace_tiles(completed, np.ones(t, bool), fixed_tiles, p)
        truth_mesh = surface_mesh(record.sdf)
        if by_tile:
            to_truth, to_ours = chamfer_by_tile(result.mesh, truth_mesh, completer.tiles_per_axis, config)
            found.append((to_truth.sum() + to_ours.sum(), record.id, to_truth, to_ours,
                          tile_labels(mask, truth, ours)))
        for name, grid, mesh in (("as is", completed, result.mesh), ("oracle", fixed, None)):
            mesh = surface_mesh(grid) if mesh is None else mesh
            metrics = compute_metrics(mesh, truth_mesh, None, grid, record.sdf, config)
            scores[name][record.category].append((metrics["f1"], metrics["cd"]))
    row = {"vanished": counts["vanished"] / max(counts["surface"], 1),
           "thin vanished": counts["thin_vanished"] / max(counts["thin"], 1),
           "thick vanished": (counts["vanished"] - counts["thin_vanished"]) / max(counts["surface"] - counts["thin"], 1),
           "spurious": counts["spurious"] / max(counts["empty"], 1)}
    for name, per_category in scores.items():
        row[f"F1 {name}"] = float(np.mean([np.mean([f1 for f1, _ in v]) for v in per_category.values()]))
        row[f"CD {name}"] = float(np.mean([np.mean([cd for _, cd in v]) for v in per_category.values()]))
    if isinstance(completer, RescueCompleter):
        row["rescued"] = rescue_line(counts, rescued_inside)
    return row, found


def rescue_line(counts: collections.Counter, inside: list[tuple[int, int]]) -> str:
    """What the rescued tiles hold, in one line (``inside``: (completion, truth) inside samples per rescued tile
    that holds ground-truth surface)."""
    line = (f"{counts['rescued']} tiles rescued, {counts['rescued_empty']} of them without ground-truth surface")
    if not inside:
        return line
    ours, truth = np.array(inside, dtype=float).T
    deep = truth > 0  # a tile whose surface is only samples at exactly 0 has nothing inside to compare with
    ratio = np.median(ours[deep] / truth[deep]) if deep.any() else float("nan")
    return (f"{line}; the other {len(inside)}: median {np.median(ours):g} samples inside in the completion against "
            f"{np.median(truth):g} in the ground truth (median ratio {ratio:.2f}; under a tenth of the truth's in "
            f"{np.mean(ours < 0.1 * truth):.0%})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="half,oct,r25,r50,r75")
    parser.add_argument("--split", default="test")
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--vae", default=None, help="P-VAE checkpoint (default: the shipped one)")
    parser.add_argument("--checkpoint", default=None, help="SLT checkpoint (default: the shipped one)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rescue", nargs="?", const="embedded", default=None, metavar="DIR",
                        help="complete with the surface rescue, exemplars from the train split of DIR (alone: the "
                             "embedded set), and say what the rescued tiles hold")
    parser.add_argument("--worst", type=int, default=0, metavar="N",
                        help="also list the N shapes with the largest CD per task and the tiles that hold it")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    completer = Completer.from_checkpoints(args.vae, args.checkpoint)
    resolution = completer.config.resolution
    records = list(open_split(ensure_dataset(resolution=resolution), args.split, resolution))
    if args.rescue is not None:
        root = ensure_dataset(resolution=resolution) if args.rescue == "embedded" else Path(args.rescue).expanduser()
        pool = list(open_split(root, "train", resolution))
        completer = RescueCompleter(completer, SurfaceRescue.from_latent_cache(completer, pool, root / "cache"))
    results = {task: task_gaps(completer, records, task, args.points, args.seed, by_tile=args.worst > 0)
               for task in args.tasks.split(",")}
    rows = {task: row for task, (row, _) in results.items()}
    rescued = {task: row.pop("rescued") for task, row in rows.items() if "rescued" in row}
    columns = list(next(iter(rows.values())))
    print("task  " + "  ".join(f"{c:>14}" for c in columns))
    for task, row in rows.items():
        print(f"{task:<5} " + "  ".join(f"{row[c]:>14.1%}" if c.endswith(("vanished", "spurious")) else
                                      f"{row[c]:>14.3f}" for c in columns))
    for task, line in rescued.items():
        print(f"{task}: {line}")
    for task, (_, found) in results.items() if args.worst > 0 else ():
        print("\n".join(worst_lines(task, found, args.worst, len(records))))


if __name__ == "__main__":
    main()
