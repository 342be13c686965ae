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
