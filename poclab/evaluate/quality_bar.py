"""The project's quality bar for the shipped tiny models, checked on the rows of an evaluation report.

The bar (``poclab/weights/MODEL_CARD.md``, "Quality"), on the embedded data set's test split:

- P-VAE reconstruction: IoU >= 0.85 and F1 >= 0.95;
- SLT completion: F1 >= 0.75 on Half and >= 0.90 on R50;
- on every task, the SLT beats both baselines, "input only" and "retrieval": a lower mean CD and a higher F1.

Each criterion is one :class:`BarCheck`. A check whose rows the report lacks (``--no-baselines``, a task left out,
``--vae-only``) is *not measured*, never met by default. Means are the table's (means over categories of
per-category means), so an ``inf`` CD (a completion with no surface) is a miss against any finite baseline, and
two ``inf`` are no win either.

Retrieval is only as strong as the shapes it searches: against the 512 embedded training shapes it is far weaker
than against the 4917 the shipped SLT learned from (``--retrieval-data``). :attr:`QualityBar.retrieval_shapes`
records how many it searched, and the text says so beside the checks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from poclab.evaluate.evaluation import INPUT_ONLY, PVAE_RECON, RETRIEVAL, SLT, TASK_NAMES, TableRow, json_safe

RECON_FLOORS: dict[str, float] = {"iou": 0.85, "f1": 0.95}  # P-VAE reconstruction, at least
COMPLETION_F1_FLOORS: dict[str, float] = {"half": 0.75, "r50": 0.90}  # the SLT's F1, at least
BASELINES = (INPUT_ONLY, RETRIEVAL)  # the SLT must beat both, on every task


@dataclass(frozen=True)
class BarCheck:
    """One criterion: ``value`` (ours) against ``reference`` (a floor, or a baseline's mean), ``met`` None when the
    report does not hold the rows it needs."""

    criterion: str
    value: float | None
    reference: float | None
    met: bool | None


@dataclass(frozen=True)
class QualityBar:
    """Every check of the bar on one report, and how many training shapes its retrieval rows searched."""

    checks: tuple[BarCheck, ...]
    retrieval_shapes: int | None = None

    @property
    def missed(self) -> tuple[BarCheck, ...]:
        return tuple(c for c in self.checks if c.met is False)

    @property
    def measured(self) -> tuple[BarCheck, ...]:
        return tuple(c for c in self.checks if c.met is not None)

    def summary(self) -> str:
        met = len(self.measured) - len(self.missed)
        line = f"quality bar: {met} of {len(self.measured)} measured checks met"
        if self.missed:
            line += f", missed: {'; '.join(c.criterion for c in self.missed)}"
        unmeasured = len(self.checks) - len(self.measured)
        if unmeasured:
            line += f" ({unmeasured} not measured: their rows are not in the report)"
        return line

    def format(self) -> str:
        """One line per check (MET / MISSED / -), then the summary."""
        width = max(len(c.criterion) for c in self.checks)
        lines = []
        for c in self.checks:
            verdict = "-" if c.met is None else ("MET" if c.met else "MISSED")
            lines.append(f"{c.criterion.ljust(width)}  {_number(c.value):>8}  vs {_number(c.reference):>8}  "
                         f"{verdict}")
        if self.retrieval_shapes is not None:
            lines.append(f"retrieval searched {self.retrieval_shapes} training shapes (for the bar, the shapes the "
                         "SLT learned from: --retrieval-data)")
        lines.append(self.summary())
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        return json_safe(dict(checks=[asdict(c) for c in self.checks], met=len(self.measured) - len(self.missed),
                              measured=len(self.measured), missed=[c.criterion for c in self.missed],
                              retrieval_shapes=self.retrieval_shapes))


def check_quality_bar(rows: Sequence[TableRow], retrieval_shapes: int | None = None) -> QualityBar:
    """The bar's checks on ``rows`` (an :class:`~poclab.evaluate.evaluation.EvaluationReport`'s), for every task of
    :data:`~poclab.evaluate.evaluation.TASK_NAMES`, in the table's order."""
    table = {(r.method, r.task): r.metrics for r in rows}
    checks = [_at_least(f"P-VAE recon {m.upper()} >= {floor}", table.get((PVAE_RECON, "recon")), m, floor)
              for m, floor in RECON_FLOORS.items()]
    for task in TASK_NAMES:
        ours = table.get((SLT, task))
        if task in COMPLETION_F1_FLOORS:
            floor = COMPLETION_F1_FLOORS[task]
            checks.append(_at_least(f"{task} SLT F1 >= {floor}", ours, "f1", floor))
        for baseline in BASELINES:
            theirs = table.get((baseline, task))
            checks.append(_beats(f"{task} SLT CD < {baseline}", ours, theirs, "cd", lower_is_better=True))
            checks.append(_beats(f"{task} SLT F1 > {baseline}", ours, theirs, "f1", lower_is_better=False))
    return QualityBar(tuple(checks), retrieval_shapes)


def _at_least(criterion: str, metrics: dict | None, name: str, floor: float) -> BarCheck:
    value = None if metrics is None else metrics.get(name)
    return BarCheck(criterion, value, floor, None if value is None else bool(value >= floor))


def _beats(criterion: str, ours: dict | None, theirs: dict | None, name: str, lower_is_better: bool) -> BarCheck:
    value = None if ours is None else ours.get(name)
    reference = None if theirs is None else theirs.get(name)
    if value is None or reference is None:
        return BarCheck(criterion, value, reference, None)
    # strict: a tie (two inf CDs, two empty completions) is no win
    met = value < reference if lower_is_better else value > reference
    return BarCheck(criterion, value, reference, bool(met))


def _number(value: float | None) -> str:
    if value is None:
        return "-"
    return "inf" if math.isinf(value) else f"{value:.4f}"
