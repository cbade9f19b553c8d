"""Differentiable forward kinematics of the SMPL skeleton and 6D rotations (torch).

Only the skeleton: joint positions and global joint rotations, no skinning
(A-NeRF needs no surface). Conventions as in the rest of mocapd: a posed point
is ``scale * model_point + trans``; local rotations are relative to the parent.
"""

from __future__ import annotations

import numpy as np
import torch

from mocapd.fitting import rotations


def rot6d_to_rotmat(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) → (..., 3, 3). The 6D form is the first two columns of R,
    ``[R[:, 0], R[:, 1]]``; Gram–Schmidt recovers an exact rotation."""
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=1e-8)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def rotmat_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 6): the first two columns, concatenated."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rotvec_to_rotmat_np(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle → (..., 3, 3) float64 (the project's numpy conversion)."""
    return rotations.rotvec_to_rotmat(np.asarray(aa, dtype=np.float64))


def rotmat_to_rotvec_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → (..., 3) axis-angle float64; R is re-orthonormalised first
    (6D poses from the optimiser are only nearly orthonormal)."""
    R = np.asarray(R, dtype=np.float64)
    u, _, vt = np.linalg.svd(R.reshape(-1, 3, 3))
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, -1] *= d[:, None]
    return rotations.rotmat_to_rotvec(u @ vt).reshape(*R.shape[:-2], 3)


def forward_kinematics(
    local_R: torch.Tensor,
    rest_joints: torch.Tensor,
    parents: np.ndarray | list[int],
    trans: torch.Tensor | None = None,
    scale: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed skeleton from local rotations.

    local_R: (T, J, 3, 3) rotation of each joint relative to its parent.
    rest_joints: (J, 3) or (T, J, 3) model-space rest joint positions (bone lengths).
    parents: (J,) parent index, -1 for the root; parents precede children.
    trans: (T, 3) world translation; scale: (T,) global scale (default 1).
    Returns (global_R (T, J, 3, 3), joints (T, J, 3)) in the world frame:
    joint m's frame maps local bone coordinates p to ``joints[m] + global_R[m] @ p``.
    """
    T, J = local_R.shape[:2]
    rest = rest_joints.expand(T, J, 3) if rest_joints.dim() == 2 else rest_joints
    g_R: list[torch.Tensor] = [None] * J  # type: ignore[list-item]
    g_p: list[torch.Tensor] = [None] * J  # type: ignore[list-item]
    for m in range(J):
        p = int(parents[m])
        if p < 0:
            g_R[m] = local_R[:, m]
            g_p[m] = rest[:, m]
        else:
            g_R[m] = g_R[p] @ local_R[:, m]
            bone = (rest[:, m] - rest[:, p]).unsqueeze(-1)  # (T, 3, 1)
            g_p[m] = g_p[p] + (g_R[p] @ bone).squeeze(-1)
    R = torch.stack(g_R, dim=1)
    X = torch.stack(g_p, dim=1)
    if scale is not None:
        X = X * scale.reshape(T, 1, 1)
    if trans is not None:
        X = X + trans.reshape(T, 1, 3)
    return R, X
