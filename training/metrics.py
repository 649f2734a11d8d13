"""Evaluation metrics of the MapAnything paper, per scene.

All geometry is in view 0's camera frame. Unless a name says ``metric``, predicted and GT scenes
are each normalised by their mean point distance over the GT valid pixels (as the loss does), so
the numbers measure shape, not scale; ``metric_scale_rel`` measures the scale.

- ``points_rel``: mean over valid pixels of |x_pred - x_gt| / |x_gt|; ``points_inlier`` (tau): the
  fraction of valid pixels with that relative error below 1.03 %.
- ``ate_rmse``: RMSE of the camera centres (the poses' translations in view 0's frame), no further
  alignment (view 0 fixes the frame; the normalisation fixes the scale).
- ``auc5``: pairwise relative poses; error = max(rotation angle, translation-direction angle) in
  degrees; AUC@5 = mean over k = 1..5 of the fraction of pairs with error < k degrees.
- ``ray_error_deg``: mean angle between predicted and GT ray directions over all pixels.
- ``metric_scale_rel``: |m * z_pred - z_gt| / z_gt for metric scenes (m the predicted metric factor).
"""

from __future__ import annotations

import math

import torch

from .geometry import matrix_from_quat, normalize

INLIER_THRESHOLD = 0.0103


def points_rel_inlier(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> tuple[float, float]:
    """pred, gt (..., 3) normalised points, valid (...) bool -> (mean relative error, inlier ratio)."""
    rel = (pred - gt).norm(dim=-1)[valid] / gt.norm(dim=-1)[valid].clamp_min(1e-12)
    if rel.numel() == 0:
        return math.nan, math.nan
    return float(rel.mean()), float((rel < INLIER_THRESHOLD).float().mean())


def ate_rmse(pred_centres: torch.Tensor, gt_centres: torch.Tensor) -> float:
    """(V, 3) camera centres -> RMSE of their distances."""
    return float(((pred_centres - gt_centres) ** 2).sum(-1).mean().sqrt())


def rotation_angle_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Angle (degrees) of R_a^T R_b for (..., 3, 3) rotations."""
    trace = (R_a.transpose(-1, -2) @ R_b).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.acos(((trace - 1) / 2).clamp(-1, 1)))


def direction_angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    cos = (normalize(a) * normalize(b)).sum(-1).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def pairwise_pose_errors(R_pred, t_pred, R_gt, t_gt) -> torch.Tensor:
    """(V, 3, 3) rotations and (V, 3) translations of cam_i in one frame -> (P,) max of rotation and
    translation-direction errors (degrees) of every pair i < j's relative pose (j in i's frame)."""
    errors = []
    V = R_pred.shape[0]
    for i in range(V):
        for j in range(i + 1, V):
            rel_Rp, rel_Rg = R_pred[i].T @ R_pred[j], R_gt[i].T @ R_gt[j]
            rel_tp, rel_tg = R_pred[i].T @ (t_pred[j] - t_pred[i]), R_gt[i].T @ (t_gt[j] - t_gt[i])
            errors.append(torch.maximum(rotation_angle_deg(rel_Rp, rel_Rg), direction_angle_deg(rel_tp, rel_tg)))
    return torch.stack(errors) if errors else torch.zeros(0)


def auc(errors_deg: torch.Tensor, max_threshold: int = 5) -> float:
    if errors_deg.numel() == 0:
        return math.nan
    return float(torch.stack([(errors_deg < k).float().mean() for k in range(1, max_threshold + 1)]).mean())


def ray_error_deg(pred_rays: torch.Tensor, gt_rays: torch.Tensor) -> float:
    return float(direction_angle_deg(pred_rays, gt_rays).mean())


def scene_metrics(pred: dict, gt: dict, b: int) -> dict[str, float]:
    """Metrics of scene ``b`` from model outputs ``pred`` and ``losses.ground_truth`` targets ``gt``."""
    valid = gt["valid"][:, b]
    z_pred = (pred["points_world"][:, b].norm(dim=-1) * valid).sum() / valid.sum().clamp_min(1)
    zp = z_pred.clamp_min(1e-8)
    rel, inlier = points_rel_inlier(pred["points_world"][:, b] / zp, gt["points_world"][:, b], valid)
    t_pred, t_gt = pred["trans"][:, b] / zp, gt["trans"][:, b]
    R_pred, R_gt = matrix_from_quat(pred["quat"][:, b]), matrix_from_quat(gt["quat"][:, b])
    out = {"points_rel": rel, "points_inlier": inlier, "ate_rmse": ate_rmse(t_pred, t_gt),
           "auc5": auc(pairwise_pose_errors(R_pred, t_pred, R_gt, t_gt)),
           "ray_error_deg": ray_error_deg(pred["ray_dirs"][:, b], gt["ray_dirs"][:, b])}
    z_gt = float(gt["z"][b])
    if bool(gt["is_metric"][b]) and z_gt > 1e-8:
        out["metric_scale_rel"] = abs(float(pred["metric_scale"][b] * z_pred) - z_gt) / z_gt
    return out
