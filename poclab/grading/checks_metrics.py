"""Checkers of notebook ex02: the metrics of the paper's appendix B (``docs/metrics.md``).

Point sets are a few hundred points, so a brute-force answer (all pairwise distances) is as quick as a k-d tree.
The two clouds have different sizes, which tells a sum from a mean and one direction from the other. Each checker
compares with :mod:`poclab.geometry.metrics` and builds the typical wrong answers from the same nearest distances.
"""

from __future__ import annotations

import numpy as np

from poclab.geometry.grid import grid_points
from poclab.geometry.metrics import (chamfer_l2, f_score, hausdorff, iou, nearest_neighbors, normal_consistency,
                                     unidirectional_hausdorff)
from poclab.grading.result import diagnose, fail, need_callable, to_float


def _sphere_points(rng: np.random.Generator, count: int, radius: float, noise: float = 0.0):
    """(count, 3) points near a sphere about the origin and their (count, 3) unit outward normals."""
    normals = rng.normal(size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals * radius + rng.normal(0.0, noise, size=(count, 3)), normals


def _clouds() -> tuple[np.ndarray, np.ndarray]:
    """A 'prediction' of 300 points and a 'ground truth' of 200, about 0.02 apart (cube units)."""
    rng = np.random.default_rng(11)
    pred, _ = _sphere_points(rng, 300, 0.62, 0.01)
    gt, _ = _sphere_points(rng, 200, 0.60)
    return pred, gt


def check_iou(iou_fn) -> None:
    """``iou(sdf_a, sdf_b)`` -> float: |A ∩ B| / |A ∪ B| of the inside sets (sdf < 0); 1 for two empty grids."""
    need_callable(iou_fn, "iou")
    points = grid_points(8)
    a = (np.linalg.norm(points, axis=1) - 0.55).reshape(8, 8, 8)
    b = (np.linalg.norm(points - [0.25, 0.0, 0.0], axis=1) - 0.5).reshape(8, 8, 8)
    a[0, 0, :4] = 0.0  # samples exactly on a's surface: not inside
    got = to_float(iou_fn(a.copy(), b.copy()), "iou(a, b)")
    inside_a, inside_b, on_a = a < 0, b < 0, a <= 0
    both, either = np.sum(inside_a & inside_b), np.sum(inside_a | inside_b)
    diagnose(got, iou(a, b), [
        (np.sum((a > 0) & (b > 0)) / np.sum((a > 0) | (b > 0)),
         "you compared the outside sets; inside is where the SDF is negative (sdf < 0)"),
        (np.sum((a >= 0) & (b >= 0)) / np.sum((a >= 0) | (b >= 0)),
         "you compared the outside sets; inside is where the SDF is negative (sdf < 0)"),
        (np.sum(on_a & inside_b) / np.sum(on_a | inside_b),
         "a sample of exactly 0 lies on the surface, not inside: use sdf < 0, not sdf <= 0"),
        (both / a.size, "you divided by the number of samples; IoU divides the intersection by the union"),
        (both / np.sum(inside_a), "you divided by the inside of the first grid only; divide by the union A ∪ B"),
        (both / (np.sum(inside_a) + np.sum(inside_b)), "you divided by |A| + |B|, which counts the overlap twice; "
                                                       "divide by the union |A ∪ B|"),
        (1.0 - both / either, "you returned 1 - IoU; IoU is |A ∩ B| / |A ∪ B| (higher is better)"),
    ], "iou(a, b)")
    empty = np.ones((8, 8, 8))
    got = to_float(iou_fn(empty.copy(), empty.copy()), "iou of two empty grids")
    if got != 1.0:
        hint = " (0 / 0: handle an empty union)" if np.isnan(got) else ""
        fail(f"two grids with no inside at all describe the same (empty) shape: their IoU is 1, yours is "
             f"{got:.4g}{hint}")


def check_chamfer(chamfer) -> None:
    """``chamfer(pred, gt)`` -> float: 1000 x (mean d(p, G)^2 + mean d(g, P)^2), the paper's Eq. 5."""
    need_callable(chamfer, "chamfer")
    pred, gt = _clouds()
    got = to_float(chamfer(pred.copy(), gt.copy()), "chamfer(pred, gt)")
    d_pg, d_gp = nearest_neighbors(pred, gt)[0], nearest_neighbors(gt, pred)[0]
    m_pg, m_gp = np.mean(d_pg**2), np.mean(d_gp**2)
    diagnose(got, chamfer_l2(pred, gt), [
        (1000 * (d_pg.mean() + d_gp.mean()), "your Chamfer distance averages plain distances; the paper's "
                                             "(Eq. 5) averages squared distances d^2"),
        (m_pg + m_gp, "your value is 1000 times too small: the paper reports CD x 1000"),
        (d_pg.mean() + d_gp.mean(), "your Chamfer distance averages plain distances (the paper's squares them, "
                                    "Eq. 5) and leaves out the factor 1000"),
        (1000 * (np.sum(d_pg**2) + np.sum(d_gp**2)), "you summed the squared distances; Eq. 5 averages each "
                                                     "direction (1/|X| sum over X)"),
        (1000 * m_pg, "you measured one direction only (prediction -> ground truth); CD adds both directions"),
        (1000 * m_gp, "you measured one direction only (ground truth -> prediction); CD adds both directions"),
        (500 * (m_pg + m_gp), "you averaged the two directions; Eq. 5 adds them"),
        (np.sqrt(1000 * (m_pg + m_gp)), "you took a square root at the end; CD is the sum of mean squared "
                                        "distances, x 1000, with no root"),
        (1000 * (np.sqrt(m_pg) + np.sqrt(m_gp)), "you took the root of each mean (an RMS distance); CD adds the "
                                                 "mean squared distances themselves"),
    ], "chamfer(pred, gt)")


def check_f_score(f_score_fn) -> None:
    """``f_score(pred, gt, threshold)`` -> (precision, recall, f1): shares of P within threshold of G and of G
    within threshold of P, and their harmonic mean (0 when both are 0)."""
    need_callable(f_score_fn, "f_score")
    rng = np.random.default_rng(12)
    gt, _ = _sphere_points(rng, 200, 0.6)
    pred = np.concatenate([_sphere_points(rng, 250, 0.61, 0.01)[0], rng.uniform(-1, 1, size=(50, 3))])
    threshold = 0.04
    answer = f_score_fn(pred.copy(), gt.copy(), threshold)
    try:
        got = [to_float(v, "f_score") for v in answer]
    except TypeError:
        got = []
    if len(got) != 3:
        fail("f_score must return three numbers: (precision, recall, f1)")
    d_pg, d_gp = nearest_neighbors(pred, gt)[0], nearest_neighbors(gt, pred)[0]
    p, r = np.mean(d_pg < threshold), np.mean(d_gp < threshold)
    h = 2 * p * r / (p + r)
    p2, r2 = np.mean(d_pg**2 < threshold), np.mean(d_gp**2 < threshold)
    diagnose(got, f_score(pred, gt, threshold), [
        ([r, p, h], "precision and recall are swapped: precision is the share of predicted points with a "
                    "ground-truth point closer than the threshold, recall the share of ground-truth points"),
        ([p, r, (p + r) / 2], "F1 is the harmonic mean 2PR / (P + R), not the arithmetic mean"),
        ([p2, r2, 2 * p2 * r2 / (p2 + r2)], "you compared squared distances with the threshold; compare the "
                                            "distances themselves"),
        ([np.sum(d_pg < threshold), np.sum(d_gp < threshold), h],
         "precision and recall are shares (count / number of points), not counts"),
    ], "(precision, recall, f1)")
    far = f_score_fn(pred.copy() + 5.0, gt.copy(), threshold)
    far = [to_float(v, "f_score") for v in far]
    if np.isnan(far).any() or not np.allclose(far, 0.0):
        fail(f"for two clouds far apart precision and recall are 0, and then F1 is 0; yours gave "
             f"{tuple(round(v, 4) for v in far)}" + (" (0 / 0 is NaN: handle P + R = 0)" if np.isnan(far[2])
                                                     else ""))


def check_hausdorff(hausdorff_fn, uhd_fn) -> None:
    """``hausdorff(pred, gt)`` -> float (Eq. 3) and ``uhd(partial, pred)`` -> float (Eq. 4, partial -> completion,
    0 for an empty partial input)."""
    need_callable(hausdorff_fn, "hausdorff")
    need_callable(uhd_fn, "uhd")
    pred, gt = _clouds()
    pred = np.concatenate([pred, [[0.0, 0.95, 0.0]]])  # one stray point: the largest gap, prediction -> gt
    d_pg, d_gp = nearest_neighbors(pred, gt)[0], nearest_neighbors(gt, pred)[0]
    got = to_float(hausdorff_fn(pred.copy(), gt.copy()), "hausdorff(pred, gt)")
    diagnose(got, hausdorff(pred, gt), [
        (d_gp.max(), "you took the largest distance in one direction only (ground truth -> prediction); HD is the "
                     "larger of both directions (Eq. 3)"),
        (min(d_pg.max(), d_gp.max()), "you took the smaller of the two directions' largest distances; HD is the "
                                      "larger (Eq. 3)"),
        (max(d_pg.mean(), d_gp.mean()), "you averaged the nearest distances; HD takes the largest"),
        (d_pg.mean() + d_gp.mean(), "you added mean distances (a Chamfer-like sum); HD is the largest nearest "
                                    "distance, in either direction"),
    ], "hausdorff(pred, gt)")
    # the same in the other direction: a stray ground-truth point makes the largest gap ground truth -> prediction
    far_gt = np.concatenate([gt, [[0.0, -0.95, 0.0]]])
    got = to_float(hausdorff_fn(pred[:-1].copy(), far_gt.copy()), "hausdorff(pred, gt)")
    diagnose(got, hausdorff(pred[:-1], far_gt), [
        (nearest_neighbors(pred[:-1], far_gt)[0].max(), "you took the largest distance in one direction only "
                                                         "(prediction -> ground truth); HD is the larger of both "
                                                         "directions (Eq. 3)"),
    ], "hausdorff(pred, gt)")
    partial = gt[gt[:, 1] < 0]  # the bottom of the ground truth was given
    got = to_float(uhd_fn(partial.copy(), pred.copy()), "uhd(partial, pred)")
    diagnose(got, unidirectional_hausdorff(partial, pred), [
        (nearest_neighbors(pred, partial)[0].max(), "you measured from the completion to the partial input; UHD "
                                                    "goes from the partial input X to the completion (Eq. 4): max "
                                                    "over x in X of d(x, completion)"),
        (hausdorff(partial, pred), "UHD is one-way (partial -> completion); you computed the two-way Hausdorff "
                                   "distance"),
        (nearest_neighbors(partial, pred)[0].mean(), "you averaged the distances from the partial input; UHD "
                                                     "takes the largest"),
    ], "uhd(partial, pred)")
    try:
        empty = to_float(uhd_fn(np.zeros((0, 3)), pred.copy()), "uhd(empty partial, pred)")
    except Exception as exc:  # noqa: BLE001 -- an empty max() is the typical failure, said in words
        fail(f"uhd raised {type(exc).__name__} for an empty partial input (0 points); return 0 there: an empty "
             "input constrains nothing")
    if empty != 0.0:
        fail(f"uhd of an empty partial input must be 0 (it constrains nothing); yours is {empty:.4g}")


def check_normal_consistency(nc_fn) -> None:
    """``normal_consistency(pred_points, pred_normals, gt_points, gt_normals)`` -> float: the mean of
    |n_x . n_y| over predicted points x, y the nearest ground-truth point (Eq. 6)."""
    need_callable(nc_fn, "normal_consistency")
    rng = np.random.default_rng(13)
    gt, gt_n = _sphere_points(rng, 400, 0.6)
    pred, pred_n = _sphere_points(rng, 300, 0.6, 0.005)
    pred_n = pred_n + rng.normal(0.0, 0.2, size=pred_n.shape)
    pred_n /= np.linalg.norm(pred_n, axis=1, keepdims=True)
    pred_n[::3] *= -1.0  # a third of the normals flipped: NC must not mind
    pred_n[:40] = rng.normal(size=(40, 3))  # and some plainly wrong
    pred_n /= np.linalg.norm(pred_n, axis=1, keepdims=True)
    got = to_float(nc_fn(pred.copy(), pred_n.copy(), gt.copy(), gt_n.copy()), "normal_consistency")
    nearest_gt = nearest_neighbors(pred, gt)[1]
    nearest_pred = nearest_neighbors(gt, pred)[1]
    dots = np.einsum("ij,ij->i", pred_n, gt_n[nearest_gt])
    diagnose(got, normal_consistency(pred, pred_n, gt, gt_n), [
        (dots.mean(), "flipped normals count against you: take the absolute value |n_x . n_y| (Eq. 6)"),
        (np.abs(np.einsum("ij,ij->i", gt_n, pred_n[nearest_pred])).mean(),
         "you paired each ground-truth point with its nearest prediction; NC goes from the prediction: for each "
         "predicted point x, y is its nearest ground-truth point"),
        (np.abs(np.einsum("ij,ij->i", pred_n, gt_n[:300])).mean(),
         "pair each predicted point with its nearest ground-truth point, not the one at the same index"),
        (np.degrees(np.arccos(np.clip(np.abs(dots), 0, 1))).mean(),
         "NC is the mean |cosine| (1 = agree), not the mean angle"),
    ], "normal_consistency", rtol=1e-4)
