"""The sampler's rows at another temperature or step count, on the first shapes of a split of the embedded data set:

    python tools/sampler_probe.py SAMPLER.pt TEMPERATURE STEPS SHAPES TASKS [POINTS [SPLIT]]
    python tools/sampler_probe.py poclab/weights/tiny_sampler.pt 0.7 8 16 oct,r75 20000
    python tools/sampler_probe.py poclab/weights/tiny_sampler.pt 0.5 4 64 oct,r25 20000 val

SPLIT is ``test`` unless given; settings are chosen on ``val`` and then reported on ``test``. Retrieval searches
the training split of ``~/.cache/poclab/shapes-r64-s0-n2560`` (the sampler's and the shipped SLT's last training
set), K = 5, one thread. ``poclab evaluate --samples 5 --temperature T --flow-steps S --split SPLIT --limit N``
scores the same settings (with the P-VAE and input-only rows besides); this script stays because the model card's
"Sampled completions" quotes its output.
"""

import os
import sys
from pathlib import Path

import torch

from poclab.complete.completer import Completer
from poclab.complete.sampling import SampledCompleter
from poclab.data.dataset import open_split
from poclab.evaluate.baselines import RetrievalIndex
from poclab.evaluate.evaluation import EvaluationConfig, evaluate
from poclab.train.cache_keys import dataset_fingerprint


def main() -> None:
    torch.set_num_threads(1)
    sampler_path, temperature, steps, limit, tasks = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), \
        int(sys.argv[4]), sys.argv[5]
    points = int(sys.argv[6]) if len(sys.argv) > 6 else 100_000
    split = sys.argv[7] if len(sys.argv) > 7 else "test"
    completer = Completer.from_checkpoints()
    sampled = SampledCompleter.over(completer, sampler_path, steps=steps, temperature=temperature)
    records = list(open_split(Path(os.path.expanduser("~/.cache/poclab/shapes-r64-s0")), split, 64))[:limit]
    pool_root = Path(os.path.expanduser("~/.cache/poclab/shapes-r64-s0-n2560"))
    pool = list(open_split(pool_root, "train", 64))
    index = RetrievalIndex.from_latent_cache(completer, pool, pool_root / "cache", progress=False,
                                             data_fingerprint=dataset_fingerprint(pool))
    config = EvaluationConfig(tasks=tuple(tasks.split(",")), points=points, samples=5, vae_recon=False)
    report = evaluate(completer, records, config, retrieval_index=index, progress=False, sampled=sampled)
    print(f"temperature {temperature} steps {steps} split {split} shapes {limit} points {points}")
    for row in report.rows:
        if row.method in ("paper", "input only"):
            continue
        m = row.metrics
        tmd = "" if m.get("tmd") is None else f" tmd {m['tmd']:.3f}"
        print(f"{row.task:5} {row.method:22} f1 {m['f1']:.3f} cd {m['cd']:.3f} iou {m['iou']:.3f}{tmd} "
              f"median {row.median_cd:.3f}")


if __name__ == "__main__":
    main()
