"""Measures what a discrete-code sampler (MaskGIT-style) would lose before it samples anything: the P-VAE
reconstruction of test shapes when every token is replaced by its nearest of K k-means codes of training tokens.

    python tools/quantized_latents.py --cache DIR/cache/latents-....npy --codes 1024 --shapes 16

The codebook is fitted by scipy's k-means (seeded, started from random tokens) on a subsample of the training
tokens; the table compares the reconstruction from the continuous tokens with the one from their quantized codes
(mean over shapes, 100k points per surface). The model card's "Sampled completions" quotes its output.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from scipy.cluster.vq import kmeans2, vq

from poclab.complete.completer import Completer
from poclab.complete.shape_input import surface_mesh
from poclab.data.subset import split_subset
from poclab.geometry.metrics import MetricConfig, compute_metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, required=True, help="a latent cache of training shapes (.npy)")
    parser.add_argument("--codes", type=int, default=1024)
    parser.add_argument("--fit-tokens", type=int, default=16384)
    parser.add_argument("--shapes", type=int, default=16, help="test shapes, taken evenly over the categories")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    latents = np.load(args.cache, mmap_mode="r")  # [S, T, D]
    tokens = np.asarray(latents).reshape(-1, latents.shape[-1])
    rng = np.random.default_rng(args.seed)
    fit = tokens[rng.choice(len(tokens), size=min(args.fit_tokens, len(tokens)), replace=False)].astype(np.float64)
    codebook, _ = kmeans2(fit, args.codes, iter=10, minit="points", seed=args.seed)
    completer = Completer.from_checkpoints()
    shapes = split_subset("test", per_category=max(1, args.shapes // 8), progress=False)
    config = MetricConfig(points=100_000)
    rows = {"continuous": [], f"{args.codes} codes": []}
    errors = []
    for shape in shapes:
        gt = surface_mesh(shape.sdf)
        means = completer.encode_grid(shape.sdf)  # [T, D]
        codes, distance = vq(means.numpy().astype(np.float64), codebook)
        errors.append(np.mean(np.abs(codebook[codes] - means.numpy())) / np.mean(np.abs(means.numpy())))
        for name, toks in (("continuous", means), (f"{args.codes} codes", torch.from_numpy(codebook[codes]).float())):
            grid = completer.decode_tokens(toks)
            rows[name].append(compute_metrics(surface_mesh(grid), gt, None, grid, shape.sdf, config))
    print(f"{len(shapes)} test shapes; codebook of {args.codes} fitted on {len(fit)} training tokens; "
          f"relative L1 error of the quantized tokens {np.mean(errors):.3f}")
    for name, scores in rows.items():
        mean = {m: float(np.mean([s[m] for s in scores])) for m in ("iou", "f1", "cd")}
        print(f"  {name:>12}: IoU {mean['iou']:.3f}  F1 {mean['f1']:.3f}  CD {mean['cd']:.3f}")


if __name__ == "__main__":
    main()
