"""The NeRF MLPs of A-NeRF: a density trunk with a skip connection and a colour
branch that also sees the encoded ray direction and the appearance code."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

# name -> (depth, width, skip layer, colour width)
ARCHITECTURES: dict[str, tuple[int, int, int, int]] = {
    "paper": (8, 256, 4, 128),  # the paper's network
    "small": (4, 128, 2, 64),  # fast variant (GPU preset)
    "tiny": (3, 64, 2, 32),  # CPU tests and the CPU bench
}


@dataclass(frozen=True)
class NetOutput:
    sigma: torch.Tensor  # (R, S) density, 1/m
    rgb: torch.Tensor  # (R, S, 3) in [0, 1]


class ANeRFMLP(nn.Module):
    """depth × width ReLU trunk on the point encoding, the input re-concatenated
    after layer ``skip``; density = ReLU(linear + noise); colour =
    128-wide layer on [feature, ray encoding, code] → 3 (sigmoid)."""

    def __init__(self, d_point: int, d_view: int, code_size: int, arch: str = "paper", density_scale: float = 1.0,
                 density_act: str = "relu"):
        super().__init__()
        self.density_scale = density_scale
        if density_act not in ("relu", "softplus"):
            raise ValueError(f"density_act must be relu or softplus, got {density_act!r}")
        self.density_act = density_act
        if arch not in ARCHITECTURES:
            raise ValueError(f"unknown A-NeRF architecture {arch!r} (one of {sorted(ARCHITECTURES)})")
        depth, width, skip, cwidth = ARCHITECTURES[arch]
        self.skip = skip
        layers = []
        for i in range(depth):
            d_in = d_point if i == 0 else width
            if i == skip:
                d_in = width + d_point
            layers.append(nn.Linear(d_in, width))
        self.trunk = nn.ModuleList(layers)
        self.sigma = nn.Linear(width, 1)
        self.feature = nn.Linear(width, width)
        self.d_view = d_view
        # colour branch: Linear([feature, h Γ(d̃), code]) → ReLU → Linear → sigmoid,
        # its first layer split so the ray part can be applied per ray (see forward)
        self.colour_in = nn.Linear(width + code_size, cwidth)
        self.colour_view = nn.Linear(d_view, cwidth, bias=False)
        self.colour_out = nn.Linear(cwidth, 3)

    def forward(
        self, e_point: torch.Tensor, h: torch.Tensor, gamma_d: torch.Tensor, code: torch.Tensor | None,
        noise_std: float = 0.0, generator: torch.Generator | None = None,
    ) -> NetOutput:
        """e_point (R, S, d_point); the ray encoding factorised as h (R, S, J) and
        Γ(d̃) (R, J, E) with J·E = d_view; code (R, C) or None.

        W · vec(h_m Γ(d̃_m)) = Σ_m h_m (W_m Γ(d̃_m)): the first colour layer is
        applied once per ray and joint, then mixed per sample by the cutoff —
        the same function as the concatenated form, at a fraction of the cost."""
        x = e_point
        for i, lin in enumerate(self.trunk):
            if i == self.skip:
                x = torch.cat([x, e_point], dim=-1)
            x = torch.relu(lin(x))
        raw = self.sigma(x).squeeze(-1)
        if noise_std > 0:
            raw = raw + noise_std * torch.randn(raw.shape, generator=generator, device=raw.device, dtype=raw.dtype)
        # density_scale multiplies the ReLU output: 1 is the paper; a larger value
        # lets a short schedule reach opaque densities (σδ ≫ 1 at δ ≈ 2 cm) sooner
        # softplus(raw − 1) never stops passing gradient (a ReLU density that starts
        # negative everywhere can die on a short schedule)
        act = torch.relu(raw) if self.density_act == "relu" else torch.nn.functional.softplus(raw - 1.0)
        sigma = act * self.density_scale
        R, S, J = h.shape
        Wv = self.colour_view.weight.reshape(-1, J, gamma_d.shape[-1])  # (cw, J, E)
        per_ray = torch.einsum("rje,cje->rjc", gamma_d, Wv)  # (R, J, cw)
        view = torch.einsum("rsj,rjc->rsc", h, per_ray)  # (R, S, cw)
        feats = [self.feature(x)]
        if code is not None and code.shape[-1] > 0:
            feats.append(code.unsqueeze(1).expand(-1, S, -1))
        y = torch.relu(self.colour_in(torch.cat(feats, dim=-1)) + view)
        rgb = torch.sigmoid(self.colour_out(y))
        return NetOutput(sigma, rgb)
