"""The quality bar's checks against hand-made table rows: floors, strict wins, inf CDs, rows that are missing."""

import json
import math

from poclab.evaluate.evaluation import INPUT_ONLY, PVAE_RECON, RETRIEVAL, SLT, TASK_NAMES, TableRow
from poclab.evaluate.quality_bar import check_quality_bar


def row(method, task, **metrics):
    return TableRow(method, task, metrics, n_shapes=4)


def full_rows(slt_cd=0.2, slt_f1=0.95, retrieval_cd=0.5, retrieval_f1=0.8, recon_iou=0.9, recon_f1=0.97):
    rows = [row(PVAE_RECON, "recon", iou=recon_iou, f1=recon_f1)]
    for task in TASK_NAMES:
        rows += [row(SLT, task, cd=slt_cd, f1=slt_f1), row(INPUT_ONLY, task, cd=math.inf, f1=0.3),
                 row(RETRIEVAL, task, cd=retrieval_cd, f1=retrieval_f1)]
    return rows


def test_every_criterion_is_one_check_and_all_are_met_by_a_clear_winner():
    bar = check_quality_bar(full_rows(), retrieval_shapes=512)
    # 2 recon floors + 2 completion floors + 5 tasks x 2 baselines x (CD, F1)
    assert len(bar.checks) == 2 + 2 + 5 * 2 * 2
    assert bar.missed == () and len(bar.measured) == len(bar.checks)
    assert "24 of 24 measured checks met" in bar.summary()
    assert "512 training shapes" in bar.format()


def test_floors_are_inclusive_and_wins_are_strict():
    at_floor = check_quality_bar(full_rows(recon_iou=0.85, slt_f1=0.90))
    assert at_floor.missed == ()  # IoU 0.85 >= 0.85, F1 0.90 >= 0.75 and >= 0.90
    below = check_quality_bar(full_rows(recon_iou=0.849, slt_f1=0.899))
    assert {c.criterion for c in below.missed} == {"P-VAE recon IOU >= 0.85", "r50 SLT F1 >= 0.9"}
    tie = check_quality_bar(full_rows(slt_cd=0.5))  # equal to retrieval's mean CD: no win
    assert {c.criterion for c in tie.missed} == {f"{t} SLT CD < retrieval" for t in TASK_NAMES}


def test_an_inf_cd_loses_to_any_finite_one_and_does_not_beat_another_inf():
    rows = full_rows(slt_cd=math.inf)
    bar = check_quality_bar(rows)
    missed = {c.criterion for c in bar.missed}
    assert {f"{t} SLT CD < retrieval" for t in TASK_NAMES} <= missed  # inf vs 0.5
    assert {f"{t} SLT CD < input only" for t in TASK_NAMES} <= missed  # inf vs inf is a tie
    document = json.loads(json.dumps(bar.to_json()))  # inf is written as a string, so the JSON stays valid
    half_cd = next(c for c in document["checks"] if c["criterion"] == "half SLT CD < input only")
    assert half_cd == dict(criterion="half SLT CD < input only", value="inf", reference="inf", met=False)
    assert document["measured"] == 24 and len(document["missed"]) == 10


def test_rows_the_report_lacks_are_not_measured_rather_than_met():
    rows = [r for r in full_rows() if r.method != RETRIEVAL and r.task not in ("r25", "r75")]
    bar = check_quality_bar(rows)
    unmeasured = [c for c in bar.checks if c.met is None]
    # retrieval on the three remaining tasks (CD, F1) and every check of r25 and r75 (2 baselines x 2 each)
    assert len(unmeasured) == 3 * 2 + 2 * 4
    assert bar.missed == () and "not measured" in bar.summary()
    assert check_quality_bar([]).measured == ()


def sampler_rows(sample_cd=0.4, sample_f1=0.93, best_cd=0.3, retrieval_best_cd=0.35, tmd=None):
    """The rows of full_rows() (SLT F1 0.95, retrieval CD 0.5) and those of --samples 5."""
    tmd = tmd or {"half": 0.2, "oct": 0.4, "r25": 0.3, "r50": 0.2, "r75": 0.1}
    rows = full_rows()
    for task in TASK_NAMES:
        rows += [row("sampler", task, cd=sample_cd, f1=sample_f1, tmd=tmd[task]),
                 row("sampler best of 5", task, cd=best_cd, f1=sample_f1),
                 row("retrieval best of 5", task, cd=retrieval_best_cd, f1=0.8)]
    return rows


def test_the_sampler_checks_join_the_bar_with_the_sampler_rows_and_each_can_fail():
    assert all("sampler" not in c.criterion for c in check_quality_bar(full_rows()).checks)
    bar = check_quality_bar(sampler_rows())
    # 24 of the SLT + 5 tasks x (CD vs retrieval, F1 vs SLT, best of 5, TMD > 0) + 2 TMD orderings
    assert len(bar.checks) == 24 + 5 * 4 + 2 and bar.missed == ()
    at = check_quality_bar(sampler_rows(sample_cd=0.5, sample_f1=0.92))  # "at most" retrieval, "within 0.03"
    assert at.missed == ()
    worse = check_quality_bar(sampler_rows(sample_cd=0.51, sample_f1=0.919, best_cd=0.35))
    assert {c.criterion for c in worse.missed} == (
        {f"{t} sampler CD <= retrieval" for t in TASK_NAMES}
        | {f"{t} sampler F1 >= SLT F1 - 0.03" for t in TASK_NAMES}
        | {f"{t} sampler best of 5 CD < retrieval best of 5" for t in TASK_NAMES})
    flat = check_quality_bar(sampler_rows(tmd={"half": 0.0, "oct": 0.4, "r25": 0.3, "r50": 0.3, "r75": 0.1}))
    assert {c.criterion for c in flat.missed} == {"half sampler TMD > 0", "TMD r50 < r25"}
