"""How the K samples of one input are drawn: the settings of :class:`~poclab.complete.sampling.SampledCompleter`.

One frozen record, checked when it is made, so that a completer, a report and the command line agree on what was
drawn (``SampledCompleter(completer, sampler, SamplingSettings(oversample=1))``). What each setting does is told
in :mod:`poclab.complete.sampling` and docs/sampling.md; every default was chosen by measurement on the validation
split (the model card, "Sampled completions"). The module loads no torch: ``poclab --help`` shows these defaults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from poclab.errors import ConfigError


# what a value out of range is told besides its range
_HINTS = {"neighbour_time": "; 0 ignores the neighbour", "mean_time": "; 0 draws sample 0 from noise alone"}


@dataclass(frozen=True)
class SamplingSettings:
    """The flow sampler's settings for K samples of one input.

    Attributes:
        steps: Euler steps of each sample drawn from noise or from a neighbour (the flow sampler's own default,
            ``poclab.models.sampler.DEFAULT_STEPS``).
        temperature: scale of their source noise: 1 samples the distribution the sampler learned, 0 makes every
            draw from noise the same.
        oversample: candidates drawn per kept sample when K > 1, of which K spread ones are kept; 1 keeps the
            first K draws.
        neighbour_time: the flow time in [0, 1) at which a neighbour start begins: 0 ignores the neighbour, near 1
            keeps it nearly as it is.
        mean_time: the flow time in [0, 1) at which sample 0 starts from the SLT's mean; 0 makes sample 0 a draw
            from noise alone, with ``steps`` and ``temperature``.
        first_steps: sample 0's Euler steps from ``mean_time`` to 1.
        first_temperature: the scale of sample 0's source noise when it starts from the mean: lower than the
            others', since it is the one answer, not one of several. With ``mean_time`` 0 neither this nor
            ``first_steps`` applies (the command line refuses them together).
    """

    steps: int = 8
    temperature: float = 0.5
    oversample: int = 4
    neighbour_time: float = 0.3
    mean_time: float = 0.3
    first_steps: int = 4
    first_temperature: float = 0.3

    def __post_init__(self) -> None:
        for name in ("steps", "oversample", "first_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        for name, lowest, below in (("temperature", 0.0, math.inf), ("first_temperature", 0.0, math.inf),
                                    ("neighbour_time", 0.0, 1.0), ("mean_time", 0.0, 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not lowest <= value < below:
                wanted = "a number >= 0" if below == math.inf else "in [0, 1)"
                raise ConfigError(f"{name} must be {wanted}, got {value!r}{_HINTS.get(name, '')}")
            object.__setattr__(self, name, float(value))  # frozen: set once, here, as a float

    @property
    def first_from_mean(self) -> bool:
        """Whether sample 0 starts from the SLT's mean (``mean_time`` > 0) rather than from noise alone."""
        return self.mean_time > 0

    def report(self, neighbour_shapes: int | None = None) -> dict:
        """How the samples were drawn, as the reports of ``complete`` and ``evaluate`` record it: ``temperature``,
        ``flow_steps``, ``oversample``, ``neighbours`` (None, or the number of training shapes that neighbour starts
        drew from and their start time) and ``first_sample`` (sample 0's start time, steps and temperature from the
        SLT's mean; None: a draw from noise like the others)."""
        neighbours = None if neighbour_shapes is None else {"shapes": int(neighbour_shapes),
                                                             "start_time": self.neighbour_time}
        first = None if not self.first_from_mean else {"mean_time": self.mean_time, "flow_steps": self.first_steps,
                                                       "temperature": self.first_temperature}
        return {"temperature": self.temperature, "flow_steps": self.steps, "oversample": self.oversample,
                "neighbours": neighbours, "first_sample": first}
