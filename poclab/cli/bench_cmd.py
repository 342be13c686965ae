"""``poclab bench [sdf|model]``: speed benchmarks that print their numbers.

``sdf`` times :func:`poclab.geometry.sdf.mesh_to_sdf` on a ~50k-face mesh at 64^3 and 128^3;
``model`` (the default) times the P-VAE and SLT inference stages (poclab.bench.models).
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from poclab.errors import PoclabError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="time SDF computation (sdf) or model inference (model)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("target", nargs="?", choices=("sdf", "model"), default="model", help="what to time")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    parser.add_argument("--checkpoint", type=Path, help="model: SLT checkpoint to time (default: the shipped one)")
    parser.add_argument("--vae", type=Path, help="model: P-VAE checkpoint to pair with --checkpoint")
    parser.add_argument("--sampler", type=Path,
                        help="model: flow sampler checkpoint to time (default: the shipped one, when there is one)")
    parser.add_argument("--neighbours", type=Path, metavar="DATA",
                        help="model: also time five samples with neighbour starts from DATA's training shapes")
    parser.add_argument("--repeats", type=int, help="timed runs per measurement; the median is reported")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.repeats is not None and args.repeats < 1:
        raise PoclabError(f"--repeats {args.repeats} must be at least 1")
    if args.target == "sdf":
        if any(value is not None for value in (args.checkpoint, args.vae, args.sampler, args.neighbours)):
            raise PoclabError("bench sdf times the SDF computation, which uses no model; drop --checkpoint, --vae, "
                              "--sampler and --neighbours")
        from poclab.bench.sdf import format_report, run_sdf_benchmark

        report = run_sdf_benchmark(repeats=args.repeats or 3)
        print(json.dumps(report) if args.json else format_report(report))
        return 0
    try:
        module = importlib.import_module("poclab.bench.models")
    except ModuleNotFoundError as exc:
        if exc.name != "poclab.bench.models":
            raise
        raise PoclabError("the model benchmark is not available in this installation; run `poclab bench sdf`") from None
    return int(module.run_benchmark(args) or 0)
