"""The A-NeRF skeleton-relative encoding (paper Sec. 3.3).

For a sample q on a ray with direction d and the posed skeleton (joint
positions J_m, global joint rotations R_m):

- relative distance v_m = ||R_m^T (q - J_m)|| with positional encoding Γ
  (the raw value plus sin/cos at 2^0 … 2^(F-1)), windowed by the cutoff
  h(v_m) = 1 − sigmoid(τ (v_m − t)) — raw value included;
- relative direction r_m = R_m^T (q − J_m) / v_m, no encoding, no cutoff;
- relative ray direction d_m = R_m^T d, encoded and windowed by h(v_m).

e = [h Γ(v), r, h Γ(d)]; the first two feed the density trunk, the third (with
the per-image appearance code) only the colour branch.
"""

from __future__ import annotations

import torch


def positional_encoding(x: torch.Tensor, n_freqs: int, include_input: bool = True) -> torch.Tensor:
    """(..., D) → (..., D·(include_input + 2F)): [x, sin(2^k x), cos(2^k x)], k < F,
    grouped per input component (so a per-component window can multiply it)."""
    parts = [x.unsqueeze(-1)] if include_input else []
    if n_freqs > 0:
        freqs = 2.0 ** torch.arange(n_freqs, dtype=x.dtype, device=x.device)
        xf = x.unsqueeze(-1) * freqs
        parts += [torch.sin(xf), torch.cos(xf)]
    out = torch.cat(parts, dim=-1)  # (..., D, 1 + 2F)
    return out.flatten(-2)


def cutoff(v: torch.Tensor, t: float, tau: float) -> torch.Tensor:
    """Window h(v) = 1 − sigmoid(τ (v − t)): ~1 near a joint, ~0 beyond t."""
    return 1.0 - torch.sigmoid(tau * (v - t))


def tau_schedule(step: int, tau_start: float, tau_max: float, decade_steps: float) -> float:
    """τ = τ0 · 10^(step / decade_steps), capped at tau_max (reference: 20, 2000, 250 000)."""
    return float(min(tau_start * 10.0 ** (step / max(decade_steps, 1.0)), tau_max))


class SkeletonEncoder:
    """Computes e = [h Γ(v), r, h Γ(d)] for samples along rays.

    n_joints: J; dist_freqs: F_v (7); ray_freqs: F_d (4); cutoff_t: t (0.5 m).
    """

    def __init__(self, n_joints: int = 24, dist_freqs: int = 7, ray_freqs: int = 4, cutoff_t: float = 0.5):
        self.J = n_joints
        self.Fv = dist_freqs
        self.Fd = ray_freqs
        self.t = cutoff_t

    @property
    def d_point(self) -> int:
        """Size of the density input: J·(1 + 2F_v) + 3J (360 + 72 = 432 at the defaults)."""
        return self.J * (1 + 2 * self.Fv) + 3 * self.J

    @property
    def d_view(self) -> int:
        """Size of the ray input: J·3·(1 + 2F_d) (648 at the defaults)."""
        return self.J * 3 * (1 + 2 * self.Fd)

    def __call__(
        self, pts: torch.Tensor, rays_d: torch.Tensor, joints: torch.Tensor, joint_R: torch.Tensor, tau: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """pts (R, S, 3) world samples; rays_d (R, 3) unit directions;
        joints (R, J, 3) and joint_R (R, J, 3, 3) of each ray's frame.

        Returns (e_point (R, S, d_point), h (R, S, J), gamma_d (R, J, 3(1 + 2F_d))):
        the ray part of e is h_m · Γ(d_m) per joint; it is returned factorised
        because Γ(d_m) is the same for every sample of a ray, so the colour
        branch can apply its first layer per ray and only mix by h per sample
        (:meth:`view_encoding` builds the explicit (R, S, d_view) form)."""
        R, S, _ = pts.shape
        diff = pts.unsqueeze(2) - joints.unsqueeze(1)  # (R, S, J, 3) world offsets
        # local = R_m^T diff: einsum over the rotation's rows
        local = torch.einsum("rjab,rsja->rsjb", joint_R, diff)
        # sqrt at 0 has an infinite gradient: keep the argument away from 0
        v = torch.sqrt((local * local).sum(-1) + 1e-10)  # (R, S, J)
        r = local / v.unsqueeze(-1)
        h = cutoff(v, self.t, tau)  # (R, S, J)
        ev = positional_encoding(v.unsqueeze(-1), self.Fv)  # (R, S, J, 1 + 2F)
        ev = (ev * h.unsqueeze(-1)).reshape(R, S, -1)
        d_loc = torch.einsum("rjab,ra->rjb", joint_R, rays_d)  # (R, J, 3)
        gd = positional_encoding(d_loc, self.Fd)  # (R, J, 3(1 + 2F))
        return torch.cat([ev, r.reshape(R, S, -1)], dim=-1), h, gd

    @staticmethod
    def view_encoding(h: torch.Tensor, gamma_d: torch.Tensor) -> torch.Tensor:
        """Explicit h Γ(d̃): (R, S, J) × (R, J, E) → (R, S, J·E)."""
        R, S, J = h.shape
        return (h.unsqueeze(-1) * gamma_d.unsqueeze(1)).reshape(R, S, -1)
