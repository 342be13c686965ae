"""What the KL weight does: reconstruction against smoothness probes, for P-VAE checkpoints trained with other weights.

    python tools/kl_sweep.py [--shapes S] [--json OUT] LABEL=CHECKPOINT ...
    python tools/kl_sweep.py "shipped 1e-6=poclab/weights/tiny_pvae.pt" "0=runs/kl_sweep/kl_0/pvae.pt" ...

Every checkpoint is scored on the first S shapes of the embedded test split (default 16):

- reconstruction: mean IoU and F1 (20k surface points, ``poclab.train.train_vae.reconstruction_scores``) and the
  mean L1 of the tiles (tile-normalized);
- the codes: RMS, posterior std and KL per tile (``latent_probes.token_statistics``);
- codes plus noise of 0.5 and 1.0 times their RMS: how much the decoded tiles change and their eikonal error
  (``latent_probes.perturbed_decoding``);
- the average of the codes of 8 shapes at each tile position (``latent_probes.averaged_code_decoding``);
- 512 draws from N(0, I) (``latent_probes.prior_decoding``);
- straight paths between 4 pairs of shapes: the eikonal error they add and their round trip
  (``latent_space.shape_path_scores``).

The model card's "KL-weight sweep" quotes this script's output; the checkpoints come from ``poclab train vae --init``
with ``--kl-weight`` (its commands are there). One thread, so that runs are comparable.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from poclab.cli.common import embedded_dataset
from poclab.complete.refine import shape_tiles
from poclab.data.dataset import open_split
from poclab.evaluate import latent_probes, latent_space
from poclab.models.checkpoint import load_checkpoint
from poclab.train.train_vae import reconstruction_scores, recorded_kl_weight

PAIRS = ((0, 1), (2, 3), (4, 5), (6, 7))  # indices into the scored shapes


def score(path: Path, records: list, config) -> dict[str, float]:
    model = load_checkpoint(path, "pvae").model
    n = config.resolution
    tiles = [shape_tiles(model, r.sdf, n) for r in records]  # S x [T, p, p, p]
    codes = torch.stack([model.encode_tiles(t) for t in tiles])  # [S, T, D]
    row: dict[str, float] = {"kl weight": recorded_kl_weight(path)}
    row |= reconstruction_scores(model, records, config)
    row["l1"] = float(np.mean([latent_probes.tile_l1(model, c, t).mean() for c, t in zip(codes, tiles)]))
    stats = [latent_probes.token_statistics(model, t) for t in tiles]
    row |= {key: float(np.mean([s[key] for s in stats])) for key in stats[0]}
    for sigma in (0.5, 1.0):
        probes = [latent_probes.perturbed_decoding(model, c, sigma, seed=i) for i, c in enumerate(codes)]
        row[f"change at {sigma} rms"] = float(np.mean([p["change"] for p in probes]))
        row[f"eikonal at {sigma} rms"] = float(np.nanmean([p["eikonal"] for p in probes]))
    row["eikonal real"] = float(np.nanmean([latent_probes.decoded_scores(model, c)["eikonal"] for c in codes]))
    averaged = [latent_probes.averaged_code_decoding(model, codes[k:k + 8]) for k in range(0, len(codes) - 7, 8)]
    row["averaged surface tiles"] = float(np.mean([a["surface tiles"] for a in averaged]))
    row["averaged round trip"] = float(np.mean([a["round trip"] for a in averaged]))
    prior = latent_probes.prior_decoding(model, 512, seed=0)
    row["prior surface tiles"], row["prior eikonal"] = prior["surface tiles"], prior["eikonal"]
    paths = [latent_space.shape_path_scores(model, records[a].sdf, records[b].sdf, count=5) for a, b in PAIRS]
    row["path eikonal added"] = float(np.nanmean([p["eikonal added"] for p in paths]))
    row["path round trip"] = float(np.nanmean([p["round trip between"] for p in paths]))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", metavar="LABEL=CHECKPOINT")
    parser.add_argument("--shapes", type=int, default=16)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    first = load_checkpoint(args.models[0].split("=", 1)[1], "pvae")
    config = first.config
    records = list(open_split(embedded_dataset(config.resolution), "test", config.resolution))[: args.shapes]
    table = {}
    for item in args.models:
        label, path = item.split("=", 1)
        table[label] = score(Path(path), records, config)
        print(label, json.dumps(table[label]), flush=True)
    columns = list(next(iter(table.values())))
    print("\n| model | " + " | ".join(columns) + " |")
    print("|" + "---|" * (len(columns) + 1))
    for label, row in table.items():
        print(f"| {label} | " + " | ".join(f"{row[c]:.4g}" for c in columns) + " |")
    if args.json:
        args.json.write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
