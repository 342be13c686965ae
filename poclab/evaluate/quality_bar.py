"""The project's quality bar for the shipped tiny models, checked on the rows of an evaluation report.

The bar (``poclab/weights/MODEL_CARD.md``, "Quality"), on the embedded data set's test split:

- P-VAE reconstruction: IoU >= 0.85 and F1 >= 0.95;
- SLT completion: F1 >= 0.75 on Half and >= 0.90 on R50;
- on every task, the SLT beats both baselines, "input only" and "retrieval": a lower mean CD and a higher F1.

With the rows of sampled completions (``--samples K``, :mod:`poclab.evaluate.sampled_rows`), the bar of the flow
sampler joins them: on every task one sample's mean CD at most retrieval's and its F1 within 0.03 of the SLT's, the
best of K samples a lower mean CD than the best of K retrieved shapes, a TMD above 0, and TMD larger the fewer tiles
are given (R75 < R50 < R25).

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
from poclab.evaluate.sampled_rows import SAMPLER, best_of

RECON_FLOORS: dict[str, float] = {"iou": 0.85, "f1": 0.95}  # P-VAE reconstruction, at least
COMPLETION_F1_FLOORS: dict[str, float] = {"half": 0.75, "r50": 0.90}  # the SLT's F1, at least
BASELINES = (INPUT_ONLY, RETRIEVAL)  # the SLT must beat both, on every task
SAMPLER_F1_MARGIN = 0.03  # one sample's F1 at least the SLT's minus this, on every task
TMD_ORDER = ("r75", "r50", "r25")  # fewer tiles given, more diverse samples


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
    best = sorted({r.method for r in rows if r.method.startswith(f"{SAMPLER} best of ")})
    if any(method == SAMPLER for method, _ in table):
        checks += sampler_checks(table, best[0].rsplit(" ", 1)[1] if best else None)
    return QualityBar(tuple(checks), retrieval_shapes)


def sampler_checks(table: dict, k: str | None) -> list[BarCheck]:
    """The flow sampler's checks (module docstring) on the table {(method, task): metrics}; ``k`` the K of the
    best-of rows ("5"), None when there are none."""
    checks = []
    for task in TASK_NAMES:
        sample = table.get((SAMPLER, task))
        checks.append(_beats(f"{task} sampler CD <= retrieval", sample, table.get((RETRIEVAL, task)), "cd",
                             lower_is_better=True, ties=True))
        slt_f1 = (table.get((SLT, task)) or {}).get("f1")
        floor = None if slt_f1 is None else slt_f1 - SAMPLER_F1_MARGIN
        checks.append(_at_least(f"{task} sampler F1 >= SLT F1 - {SAMPLER_F1_MARGIN}", sample, "f1", floor))
        if k is not None:
            checks.append(_beats(f"{task} sampler best of {k} CD < retrieval best of {k}",
                                 table.get((best_of(int(k), SAMPLER), task)),
                                 table.get((best_of(int(k), RETRIEVAL), task)), "cd", lower_is_better=True))
        checks.append(_at_least(f"{task} sampler TMD > 0", sample, "tmd", 0.0, strict=True))
    for fewer, more in zip(TMD_ORDER, TMD_ORDER[1:]):
        checks.append(_beats(f"TMD {fewer} < {more}", table.get((SAMPLER, fewer)), table.get((SAMPLER, more)), "tmd",
                             lower_is_better=True))
    return checks


def _at_least(criterion: str, metrics: dict | None, name: str, floor: float | None, strict: bool = False) -> BarCheck:
    value = None if metrics is None else metrics.get(name)
    if value is None or floor is None:
        return BarCheck(criterion, value, floor, None)
    return BarCheck(criterion, value, floor, bool(value > floor if strict else value >= floor))


def _beats(criterion: str, ours: dict | None, theirs: dict | None, name: str, lower_is_better: bool,
           ties: bool = False) -> BarCheck:
    value = None if ours is None else ours.get(name)
    reference = None if theirs is None else theirs.get(name)
    if value is None or reference is None:
        return BarCheck(criterion, value, reference, None)
    # strict unless ``ties`` ("at most"); two inf CDs (empty completions) are never a win
    if ties and value == reference:
        return BarCheck(criterion, value, reference, not math.isinf(value))
    met = value < reference if lower_is_better else value > reference
    return BarCheck(criterion, value, reference, bool(met))


def _number(value: float | None) -> str:
    if value is None:
        return "-"
    return "inf" if math.isinf(value) else f"{value:.4f}"
