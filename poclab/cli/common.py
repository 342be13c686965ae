"""Pieces several commands share: where ``--data`` points, checks of an input before the work, and how metric
values are printed."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from poclab.complete.sampling_settings import SamplingSettings
from poclab.errors import PoclabError, SDFError


# Build time of the embedded set at 64^3 on 2 CPU cores, in minutes: the base of build_estimate's printed estimate.
BUILD_MINUTES_64 = 15.0


def embedded_dataset(resolution: int, progress: bool = True) -> Path:
    """The embedded data set at ``resolution``, built first (saying so on stderr) when it is not there yet;
    ``progress`` shows the build's progress bar."""
    from poclab.data.dataset import DEFAULT_COUNT, dataset_ready, default_dataset_dir, ensure_dataset

    if not dataset_ready(resolution=resolution):
        print(f"poclab: building the embedded data set ({DEFAULT_COUNT} shapes at {resolution}^3) in "
              f"{default_dataset_dir(resolution)}: once, {build_estimate(resolution)} on 2 cores, resumable",
              file=sys.stderr)
    return Path(ensure_dataset(resolution=resolution, progress=progress))


def build_estimate(resolution: int) -> str:
    """About how long the embedded set takes to build at ``resolution`` on 2 cores, e.g. "about 2 hours"."""
    minutes = BUILD_MINUTES_64 * (resolution / 64) ** 3
    if minutes >= 90:
        return f"about {minutes / 60:.0f} hours"
    return f"about {max(1, round(minutes))} minute{'s' if round(minutes) > 1 else ''}"


def data_root(data, resolution: int, progress: bool = True) -> Path:
    """The data set to read for ``--data``; a folder of meshes or SDF files becomes one first (said on stderr)."""
    from poclab.data.mesh_dataset import dataset_for

    root = dataset_for(data, resolution, progress)
    if Path(root) != Path(data):
        print(f"poclab: {data} holds meshes or SDF files; using the data set made of them in {root} (kept up to "
              "date there; `poclab dataset meshes` builds one with other splits or sign)", file=sys.stderr)
    return Path(root)


def check_has_surface(sdf: np.ndarray, source, sign: str, otherwise: str) -> None:
    """SDFError, before any work, when the input's SDF has no zero crossing: there is no shape to score against.

    ``otherwise`` ends the message: what else the user can do (e.g. "--no-metrics to complete it without scores").
    """
    if (sdf < 0).any() and (sdf > 0).any():
        return
    no_inside = not (sdf < 0).any()
    is_mesh = Path(source).suffix.lower() != ".npz"  # --sign applies to meshes only
    hint = "use "
    if no_inside and is_mesh and sign == "winding":
        hint = "an open or flat mesh has no inside for the winding sign: try --sign shell, or "
    raise SDFError(f"{source}: its SDF has no {'inside' if no_inside else 'outside'} (no zero crossing), so it "
                   f"holds no surface to measure against; {hint}{otherwise}")


def finite_or_none(value: float | None) -> float | None:
    """A metric for JSON: None where it is missing or infinite (JSON has no inf)."""
    return None if value is None or not math.isfinite(value) else value


def format_metric(value: float | None) -> str:
    """A metric for a printed line: four decimals, ``inf``, or ``-`` where it is missing."""
    if value is None:
        return "-"
    return "inf" if math.isinf(value) else f"{value:.4f}"


def check_output_file(out: Path, example: str) -> None:
    """PoclabError unless ``out`` (an ``-o`` argument) names a file in a folder that exists.

    Every command's output file follows the same rule: its folder must exist already, so that a mistyped folder
    is refused in one line rather than made.
    """
    if out.is_dir():
        raise PoclabError(f"-o {out} is a directory; give a file name such as {out / example}")
    if not out.parent.exists():
        raise PoclabError(f"-o {out}: directory {out.parent} does not exist; create it first")


def format_json(value, indent: int = 2, _depth: int = 0) -> str:
    """``value`` as indented JSON, with each list of plain values (tile indices, say) kept on one line.

    ``json.dumps(value, indent=2)`` puts every element of a list on a line of its own, so a report's 32 given tiles
    would take 32 lines; the text parses back to the same value either way.
    """
    pad, inner = " " * (indent * _depth), " " * (indent * (_depth + 1))
    if isinstance(value, dict) and value:
        items = (f"{inner}{json.dumps(str(key))}: {format_json(item, indent, _depth + 1)}"
                 for key, item in value.items())
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, (list, tuple)) and any(isinstance(item, (dict, list, tuple)) for item in value):
        items = (f"{inner}{format_json(item, indent, _depth + 1)}" for item in value)
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return json.dumps(value)


# the library's defaults: its settings module loads no torch, so `poclab --help` stays quick
SAMPLING_DEFAULTS = SamplingSettings()


def add_sampling_arguments(parser) -> None:
    """``--temperature``, ``--flow-steps``, ``--oversample``, ``--neighbours``, ``--neighbour-time``,
    ``--mean-time``, ``--first-steps`` and ``--first-temperature``, the flow sampler's settings, for ``--samples``."""
    parser.add_argument("--temperature", type=float, metavar="T",
                        help=f"with --samples: scale of the sampler's source noise (default "
                             f"{SAMPLING_DEFAULTS.temperature}; "
                             "0 makes every draw from noise the same, 1 draws from what the sampler learned)")
    parser.add_argument("--flow-steps", type=int, metavar="N",
                        help=f"with --samples: Euler steps per sample, sample 0's aside (default "
                             f"{SAMPLING_DEFAULTS.steps})")
    parser.add_argument("--oversample", type=int, metavar="M",
                        help=f"with --samples K > 1: draw M x K candidates and keep K spread ones (default "
                             f"{SAMPLING_DEFAULTS.oversample}; 1 keeps the first K draws)")
    parser.add_argument("--neighbours", type=Path, metavar="DATA",
                        help="with --samples K > 1: start samples 1 to K-1 from the K-1 training shapes of this data "
                             "set nearest at the given tiles (neighbour starts; its latents are encoded once and "
                             "cached in DATA/cache)")
    parser.add_argument("--neighbour-time", type=float, metavar="T",
                        help=f"with --neighbours: the flow time in [0, 1) at which a neighbour start begins "
                             f"(default {SAMPLING_DEFAULTS.neighbour_time}; 0 ignores the neighbour, near 1 keeps it)")
    parser.add_argument("--mean-time", type=float, metavar="T",
                        help=f"with --samples: the flow time in [0, 1) at which sample 0 starts from the SLT's mean "
                             f"(default {SAMPLING_DEFAULTS.mean_time}; 0 draws it from noise alone, "
                             "with --flow-steps and --temperature)")
    parser.add_argument("--first-steps", type=int, metavar="N",
                        help=f"with --samples: sample 0's Euler steps from --mean-time (default "
                             f"{SAMPLING_DEFAULTS.first_steps})")
    parser.add_argument("--first-temperature", type=float, metavar="T",
                        help=f"with --samples: the temperature of sample 0's draw from --mean-time (default "
                             f"{SAMPLING_DEFAULTS.first_temperature}; the other samples take --temperature)")


def check_sampling_arguments(args) -> None:
    """PoclabError when a sampler setting is given without ``--samples`` or is out of range."""
    given = [flag for flag, value in (("--sampler", args.sampler), ("--temperature", args.temperature),
                                      ("--flow-steps", args.flow_steps), ("--oversample", args.oversample),
                                      ("--neighbours", args.neighbours), ("--neighbour-time", args.neighbour_time),
                                      ("--mean-time", args.mean_time), ("--first-steps", args.first_steps),
                                      ("--first-temperature", args.first_temperature))
             if value is not None]
    if given and args.samples is None:
        raise PoclabError(f"{' and '.join(given)} set the flow sampler of --samples K; add --samples K, or drop "
                          f"{'it' if len(given) == 1 else 'them'}")
    if args.temperature is not None and not (math.isfinite(args.temperature) and args.temperature >= 0):
        raise PoclabError(f"--temperature must be a number >= 0, got {args.temperature}")
    if args.flow_steps is not None and args.flow_steps < 1:
        raise PoclabError(f"--flow-steps must be at least 1, got {args.flow_steps}")
    if args.oversample is not None and args.oversample < 1:
        raise PoclabError(f"--oversample must be at least 1, got {args.oversample}; 1 keeps the first K draws")
    if args.neighbour_time is not None and args.neighbours is None:
        raise PoclabError("--neighbour-time sets the start of neighbour starts; add --neighbours DATA, or drop it")
    if args.neighbour_time is not None and not 0 <= args.neighbour_time < 1:
        raise PoclabError(f"--neighbour-time must be in [0, 1), got {args.neighbour_time}")
    if args.mean_time is not None and not 0 <= args.mean_time < 1:
        raise PoclabError(f"--mean-time must be in [0, 1), got {args.mean_time}; 0 draws sample 0 from noise alone")
    if args.first_steps is not None and args.first_steps < 1:
        raise PoclabError(f"--first-steps must be at least 1, got {args.first_steps}")
    if args.first_temperature is not None and not (math.isfinite(args.first_temperature)
                                                   and args.first_temperature >= 0):
        raise PoclabError(f"--first-temperature must be a number >= 0, got {args.first_temperature}")
    for flag, value, other in (("--first-steps", args.first_steps, "--flow-steps"),
                               ("--first-temperature", args.first_temperature, "--temperature")):
        if value is not None and args.mean_time == 0:
            raise PoclabError(f"{flag} sets sample 0's draw from the SLT's mean, which --mean-time 0 leaves out "
                              f"(sample 0 then takes {other}); drop one of them")


def sampling_settings(args) -> SamplingSettings:
    """The sampler's settings that ``--temperature``, ``--flow-steps``, ``--oversample``, ``--neighbour-time``,
    ``--mean-time``, ``--first-steps`` and ``--first-temperature`` set, the library's defaults where a flag is not
    given (the neighbours themselves: :func:`neighbour_index`)."""
    given = {"temperature": args.temperature, "steps": args.flow_steps, "oversample": args.oversample,
             "neighbour_time": args.neighbour_time, "mean_time": args.mean_time, "first_steps": args.first_steps,
             "first_temperature": args.first_temperature}
    return SamplingSettings(**{name: value for name, value in given.items() if value is not None})


def neighbour_index(completer, root: Path):
    """The ``RetrievalIndex`` of neighbour starts: the training shapes of the data set at ``root``, the one
    ``--neighbours`` names (:func:`data_root` of it)."""
    from poclab.complete.retrieval_index import RetrievalIndex

    return RetrievalIndex.from_training_split(completer, root,
                                              fix="neighbour starts start from them: name another --neighbours DATA")
