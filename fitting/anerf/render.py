"""Ray bounds, coarse/fine sampling and volume rendering (paper Eq. 3)."""

from __future__ import annotations

import torch


def cylinder_near_far(
    rays_o: torch.Tensor, rays_d: torch.Tensor, center: torch.Tensor, up: torch.Tensor,
    radius: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Intersect rays with a finite cylinder around the person.

    rays_o, rays_d (R, 3) world (d unit); per ray: center (R, 3) a point on the
    axis, up (3,) or (R, 3) unit axis, radius (R,), lo/hi (R,) extent along the
    axis measured from ``center``. Returns (near, far, hit) with (R,) each;
    rays that miss get near = far = 0 and hit = False.
    """
    up = up.expand_as(rays_d)
    oc = rays_o - center
    o_par = (oc * up).sum(-1)
    d_par = (rays_d * up).sum(-1)
    o_perp = oc - o_par.unsqueeze(-1) * up
    d_perp = rays_d - d_par.unsqueeze(-1) * up
    a = (d_perp * d_perp).sum(-1)
    b = 2 * (o_perp * d_perp).sum(-1)
    c = (o_perp * o_perp).sum(-1) - radius**2
    disc = b * b - 4 * a * c
    big = torch.full_like(a, 1e6)
    safe_a = torch.where(a > 1e-12, a, torch.ones_like(a))
    sq = torch.sqrt(torch.clamp(disc, min=0.0))
    t0 = torch.where(a > 1e-12, (-b - sq) / (2 * safe_a), -big)
    t1 = torch.where(a > 1e-12, (-b + sq) / (2 * safe_a), big)
    inside_side = torch.where(a > 1e-12, disc >= 0, c <= 0)  # parallel rays: inside or never
    # slab along the axis
    safe_dp = torch.where(d_par.abs() > 1e-12, d_par, torch.full_like(d_par, 1e-12))
    s0 = (lo - o_par) / safe_dp
    s1 = (hi - o_par) / safe_dp
    smin = torch.where(d_par.abs() > 1e-12, torch.minimum(s0, s1), torch.where((o_par >= lo) & (o_par <= hi), -big, big))
    smax = torch.where(d_par.abs() > 1e-12, torch.maximum(s0, s1), torch.where((o_par >= lo) & (o_par <= hi), big, -big))
    near = torch.maximum(torch.maximum(t0, smin), torch.zeros_like(t0))
    far = torch.minimum(t1, smax)
    hit = inside_side & (far > near + 1e-4)
    zero = torch.zeros_like(near)
    return torch.where(hit, near, zero), torch.where(hit, far, zero), hit


def stratified_samples(
    near: torch.Tensor, far: torch.Tensor, n: int, perturb: bool, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(R,) bounds → (R, n) depths, one per equal bin (jittered in the bin when perturb)."""
    u = torch.linspace(0.0, 1.0, n + 1, device=near.device, dtype=near.dtype)
    lo, hi = u[:-1], u[1:]
    if perturb:
        r = torch.rand((near.shape[0], n), generator=generator, device=near.device, dtype=near.dtype)
        frac = lo + (hi - lo) * r
    else:
        frac = (0.5 * (lo + hi)).expand(near.shape[0], n)
    return near.unsqueeze(-1) + (far - near).unsqueeze(-1) * frac


def pdf_samples(
    z: torch.Tensor, weights: torch.Tensor, n: int, perturb: bool, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Hierarchical sampling: n depths (R, n) drawn from the piecewise-constant
    distribution of the coarse weights (R, S) over the bins between coarse samples."""
    mids = 0.5 * (z[:, 1:] + z[:, :-1])  # (R, S-1) bin edges
    w = weights[:, 1:-1].detach() + 1e-5  # (R, S-2) one per bin
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], dim=-1)  # (R, S-1)
    if perturb:
        u = torch.rand((z.shape[0], n), generator=generator, device=z.device, dtype=z.dtype)
    else:
        u = torch.linspace(0.0, 1.0, n, device=z.device, dtype=z.dtype).expand(z.shape[0], n).contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True)
    below = torch.clamp(idx - 1, min=0)
    above = torch.clamp(idx, max=cdf.shape[-1] - 1)
    cdf_b, cdf_a = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    bin_b, bin_a = torch.gather(mids, 1, below), torch.gather(mids, 1, above)
    denom = torch.where(cdf_a - cdf_b < 1e-5, torch.ones_like(cdf_a), cdf_a - cdf_b)
    t = (u - cdf_b) / denom
    return (bin_b + t * (bin_a - bin_b)).detach()


def volume_render(
    sigma: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, bg: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 3: C = Σ_i T_i (1 − exp(−σ_i δ_i)) c_i with T_i = exp(−Σ_{j<i} σ_j δ_j),
    then the known background composited: C + (1 − Σ w_i) · bg.

    sigma (R, S), rgb (R, S, 3), z (R, S) sorted depths (distance along a unit
    ray), bg (R, 3). The last interval repeats the one before it (a finite
    slab, so the background stays visible behind empty space).
    Returns (colour (R, 3), accumulated opacity (R,), weights (R, S))."""
    delta = z[:, 1:] - z[:, :-1]
    delta = torch.cat([delta, delta[:, -1:]], dim=-1)
    tau = sigma * delta
    alpha = 1.0 - torch.exp(-tau)
    # exclusive cumulative sum: transmittance before each sample
    T = torch.exp(-torch.cat([torch.zeros_like(tau[:, :1]), torch.cumsum(tau, -1)[:, :-1]], dim=-1))
    w = T * alpha
    acc = w.sum(-1)
    col = (w.unsqueeze(-1) * rgb).sum(1)
    if bg is not None:
        col = col + (1.0 - acc).unsqueeze(-1) * bg
    return col, acc, w
