"""The ``poclab`` command line.

Each sub-command lives in its own module of this package and exposes ``register(subparsers)``, which adds its parser
and sets ``func`` to a function taking the parsed arguments and returning an exit status. Errors the user can fix
(:class:`poclab.errors.PoclabError`) print one line, ``poclab: error: ...``, and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from poclab import __version__

# Sub-command modules, in the order `poclab --help` lists them.
COMMAND_MODULES = (
    "sdf_cmd",
    "mesh_cmd",
    "metrics_cmd",
    "dataset_cmd",
    "train_cmd",
    "complete_cmd",
    "evaluate_cmd",
    "refine_cmd",
    "bench_cmd",
    "export_cmd",
    "grade_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="poclab",
        description="Partial object completion with SDF latent transformers: SDFs, tiles, P-VAE, SLT, metrics.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"poclab.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"poclab.cli.{name}":
                continue  # a command not written yet
            raise
        module.register(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so that ``finally`` blocks run (worker pools are shut down,
    temporary files removed) instead of the process vanishing with its children still running."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    if threading.current_thread() is not threading.main_thread():  # signal handlers belong to the main thread
        return _run(argv)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _run(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(argv: list[str] | None) -> int:
    from poclab.errors import PoclabError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    seed = getattr(args, "seed", None)
    if isinstance(seed, int) and seed < 0:  # numpy's generators take no negative seeds
        print(f"poclab: error: --seed must be a non-negative integer, got {seed}", file=sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except PoclabError as exc:
        print(f"poclab: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written (permissions, a full disk, a directory)
        print(f"poclab: error: {exc}; check the path and its permissions", file=sys.stderr)
        return 2
    except MemoryError:
        print("poclab: error: out of memory; use a smaller resolution (-r), batch (--batch) or --points",
              file=sys.stderr)
        return 2
    except Terminated:
        print("poclab: terminated; work written so far is kept (rerun to resume)", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print("poclab: interrupted; work written so far is kept (rerun to resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
