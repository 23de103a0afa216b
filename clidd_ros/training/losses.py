"""The three training losses of the paper (Sec. 3.4): DualSoftmax, Orthogonal-Procrustes and
UnfoldSoftmax. Exact formulations are documented in docs/training.md."""
from __future__ import annotations

import torch
import torch.nn.functional as F

TEMPERATURE = 20.0
DUSTBIN_LOGIT = 0.0


def dual_softmax_loss(desc_a: torch.Tensor, desc_b: torch.Tensor, visible: torch.Tensor,
                      temperature: float = TEMPERATURE) -> torch.Tensor:
    """-mean log diag(softmax_r(tS) * softmax_c(tS)) over visible correspondences of one image.

    desc_a, desc_b: (N, D) unit descriptors of corresponding points; visible: (N,) bool.
    The softmaxes run over the visible points only (invisible ones have no partner).
    """
    a, b = desc_a[visible], desc_b[visible]
    if a.shape[0] < 2:
        return desc_a.sum() * 0.0
    logits = temperature * (a @ b.t())
    log_p = 2.0 * logits.diagonal() - torch.logsumexp(logits, 1) - torch.logsumexp(logits, 0)
    return -log_p.mean()


def similarity_distillation_loss(desc_a: torch.Tensor, desc_b: torch.Tensor,
                                 ref_a: torch.Tensor, ref_b: torch.Tensor,
                                 visible: torch.Tensor,
                                 temperature: float = TEMPERATURE) -> torch.Tensor:
    """KL(reference || student) of the row and of the column softmaxes of tS, one image.

    desc_a, desc_b: (N, D) student descriptors of corresponding points; ref_a, ref_b: (N, D')
    a reference network's descriptors of the same points (D' may differ from D: only the
    similarity matrices are compared). Over the visible points, as ``dual_softmax_loss``.
    Unlike that loss, which only asks that each point's partner wins and saturates once it
    does, this carries how much every other point resembles it in the reference, which is
    what a student that generalises better knows and a larger one can learn from.
    """
    a, b = desc_a[visible], desc_b[visible]
    if a.shape[0] < 2:
        return desc_a.sum() * 0.0
    student = temperature * (a @ b.t())
    with torch.no_grad():
        reference = temperature * (ref_a[visible] @ ref_b[visible].t())
    rows = F.kl_div(torch.log_softmax(student, 1), torch.log_softmax(reference, 1),
                    reduction="batchmean", log_target=True)
    cols = F.kl_div(torch.log_softmax(student, 0).t(), torch.log_softmax(reference, 0).t(),
                    reduction="batchmean", log_target=True)
    return 0.5 * (rows + cols)


def procrustes_targets(teacher: torch.Tensor, dim: int) -> torch.Tensor:
    """Rank-``dim`` approximation U_C S_C of the (B*N, C_t) teacher descriptors, rows unit norm."""
    u, s, _ = torch.linalg.svd(teacher, full_matrices=False)
    low_rank = u[:, :dim] * s[:dim]
    return F.normalize(low_rank, dim=1)


def orthogonal_procrustes_loss(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """mean (1 - diag(D_n Omega D_A^T))^2 with Omega the orthogonal map best aligning D_n to D_A.

    student: (B*N, C) unit descriptors D_A; teacher: (B*N, C_t) unit teacher descriptors.
    Omega = V U^T from the SVD U S V^T of D_A^T D_n (no gradient through Omega or the target).
    """
    with torch.no_grad():
        target = procrustes_targets(teacher.float(), student.shape[1])
        u, _, vh = torch.linalg.svd(student.detach().t() @ target)
        omega = vh.t() @ u.t()
    aligned = target @ omega
    cosine = (aligned * student).sum(dim=1)
    return ((1.0 - cosine) ** 2).mean()


DETECTION_TARGETS = ("nearest", "bilinear")


def _keypoint_mass(keypoints: torch.Tensor, height: int, width: int, target: str
                   ) -> torch.Tensor:
    """(H, W) map of keypoint mass: 1 on the pixel nearest each keypoint ("nearest"), or 1
    split over the four pixels around it by bilinear weights ("bilinear")."""
    mass = torch.zeros(height * width, dtype=torch.float64)
    x, y = keypoints[:, 0].double(), keypoints[:, 1].double()
    if target == "nearest":
        corners = [(x.round(), y.round(), torch.ones_like(x))]
    else:
        x0, y0 = x.floor(), y.floor()
        fx, fy = x - x0, y - y0
        corners = [(x0, y0, (1 - fx) * (1 - fy)), (x0 + 1, y0, fx * (1 - fy)),
                   (x0, y0 + 1, (1 - fx) * fy), (x0 + 1, y0 + 1, fx * fy)]
    for cx, cy, weight in corners:
        index = cy.long().clamp(0, height - 1) * width + cx.long().clamp(0, width - 1)
        mass.index_add_(0, index, weight)
    return mass.view(height, width)


def unfold_softmax_loss(logits: torch.Tensor, keypoints: list[torch.Tensor], cell: int = 8,
                        target: str = "nearest") -> torch.Tensor:
    """Detection loss on the raw (B, 1, H, W) logit map against teacher keypoints.

    The map is unfolded into non-overlapping cell x cell windows; each window is one
    classification over its cell^2 pixels plus a dustbin with a fixed logit of 0. A window
    holding teacher keypoints targets them (uniformly when several); an empty window targets
    the dustbin. This keeps the logits calibrated (0 = "no keypoint") without any activation.

    ``target="bilinear"`` spreads each sub-pixel keypoint over its four neighbouring pixels,
    so the window softmax learns where between pixels it lies and the soft-argmax refinement
    at inference (postprocess.soft_argmax_refine) can recover it; a window holding less than
    one keypoint's mass gives the rest to the dustbin. "nearest" (the paper) rounds.
    """
    if target not in DETECTION_TARGETS:
        raise ValueError(f"detection target must be one of {DETECTION_TARGETS}, got {target!r}")
    batch, _, height, width = logits.shape
    windows = F.pixel_unshuffle(logits, cell)  # (B, cell^2, H/cell, W/cell)
    dustbin = torch.full_like(windows[:, :1], DUSTBIN_LOGIT)
    log_prob = torch.log_softmax(torch.cat([windows, dustbin], dim=1), dim=1)
    mass = torch.stack([_keypoint_mass(kps, height, width, target) for kps in keypoints])
    pixels = F.pixel_unshuffle(mass[:, None].to(log_prob), cell)
    rest = (1.0 - pixels.sum(dim=1, keepdim=True)).clamp(min=0.0)
    target_prob = torch.cat([pixels, rest], dim=1)
    target_prob = target_prob / target_prob.sum(dim=1, keepdim=True)
    return -(target_prob * log_prob).sum(dim=1).mean()
