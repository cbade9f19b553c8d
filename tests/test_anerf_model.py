"""A-NeRF building blocks: encoding, FK, networks, rendering, losses, background."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="PyTorch (the refine extra) is not installed (make setup REFINE=0)")

from mocapd.fitting.anerf.encoding import SkeletonEncoder, cutoff, positional_encoding, tau_schedule  # noqa: E402
from mocapd.fitting.anerf.fk import (  # noqa: E402
    forward_kinematics,
    rot6d_to_rotmat,
    rotmat_to_rot6d,
    rotmat_to_rotvec_np,
    rotvec_to_rotmat_np,
)
from mocapd.fitting.anerf.losses import acceleration_prior, gauge_anchor, pose_regulariser  # noqa: E402
from mocapd.fitting.anerf.network import ANeRFMLP  # noqa: E402
from mocapd.fitting.anerf.render import (  # noqa: E402
    cylinder_near_far,
    pdf_samples,
    stratified_samples,
    volume_render,
)
from mocapd.fitting.anerf.scene import estimate_background  # noqa: E402
from mocapd.fitting.types import SMPL_PARENTS  # noqa: E402

pytestmark = pytest.mark.torch


def test_pose_regulariser_per_frame_is_the_papers_one_tolerance_for_the_whole_pose():
    """Eq. 2: d(θ_k − θ̂_k) = max(‖θ_k − θ̂_k‖² − ε, 0) per frame. Frame 0: two joints
    change by 0.1 (0.01 each, 0.02 together); frame 1: one joint by 0.2 (0.04)."""
    r0 = torch.zeros(2, 24, 6, dtype=torch.float64)
    r = r0.clone()
    r[0, 5, 0] = r[0, 7, 3] = 0.1
    r[1, 3, 2] = 0.2
    r[1, 0, 0] = 3.0  # the root: excluded in both forms
    # per frame: frame 0 0.02 - 0.01 = 0.01, frame 1 0.04 - 0.01 = 0.03; mean 0.02
    assert float(pose_regulariser(r, r0, 0.01, per="frame")) == pytest.approx(0.02, abs=1e-12)
    # per joint: frame 0 each 0.01 - 0.01 = 0 (free), frame 1 0.03; mean 0.015
    assert float(pose_regulariser(r, r0, 0.01, per="joint")) == pytest.approx(0.015, abs=1e-12)
    assert float(pose_regulariser(r, r0, 0.01)) == pytest.approx(0.015, abs=1e-12)  # the default
    x = r.clone().requires_grad_(True)  # the gradient: 2 Δ / T on every joint of a frame over ε
    pose_regulariser(x, r0, 0.01, per="frame").backward()
    g = torch.zeros_like(r)
    g[0, 5, 0] = g[0, 7, 3] = 0.1
    g[1, 3, 2] = 0.2
    assert torch.allclose(x.grad, g, atol=1e-12)


def test_encoding_sizes_follow_the_reference():
    enc = SkeletonEncoder()  # 24 joints, 7 distance and 4 ray frequencies
    assert enc.d_point == 24 * 15 + 72 == 432
    assert enc.d_view == 24 * 3 * 9 == 648
    x = torch.tensor([[0.3, -1.0]])
    pe = positional_encoding(x, 2)
    assert pe.shape == (1, 2 * 5)
    assert torch.allclose(pe[0, :5], torch.tensor([0.3, np.sin(0.3), np.sin(0.6), np.cos(0.3), np.cos(0.6)]).float())


def test_cutoff_and_tau_schedule():
    v = torch.tensor([0.0, 0.5, 1.5])
    h = cutoff(v, 0.5, 20.0)
    assert h[0] > 0.99 and abs(float(h[1]) - 0.5) < 1e-6 and h[2] < 1e-8
    assert tau_schedule(0, 20, 2000, 250_000) == 20.0
    assert abs(tau_schedule(250_000, 20, 2000, 250_000) - 200.0) < 1e-9
    assert tau_schedule(10**7, 20, 2000, 250_000) == 2000.0


def test_encoding_is_invariant_to_global_rigid_motion():
    g = torch.Generator().manual_seed(0)
    R = rot6d_to_rotmat(torch.randn(1, 24, 6, generator=g))
    J = torch.randn(1, 24, 3, generator=g) * 0.4
    pts = torch.randn(1, 5, 3, generator=g) * 0.5
    d = torch.nn.functional.normalize(torch.randn(1, 3, generator=g), dim=-1)
    Q = rot6d_to_rotmat(torch.randn(6, generator=g))
    tr = torch.tensor([0.3, -2.0, 1.0])
    enc = SkeletonEncoder()
    a = enc(pts, d, J, R, 50.0)
    b = enc(pts @ Q.T + tr, d @ Q.T, J @ Q.T + tr, Q @ R, 50.0)
    for x, y in zip(a, b, strict=False):
        assert torch.allclose(x, y, atol=1e-4)
    # direction part is a unit vector per joint
    r = a[0][..., 360:].reshape(1, 5, 24, 3)
    assert torch.allclose(r.norm(dim=-1), torch.ones(1, 5, 24), atol=1e-5)


def test_factorised_colour_layer_equals_concatenated_form():
    torch.manual_seed(0)
    enc = SkeletonEncoder()
    net = ANeRFMLP(enc.d_point, enc.d_view, 16, "tiny")
    R = rot6d_to_rotmat(torch.randn(3, 24, 6))
    J = torch.randn(3, 24, 3) * 0.3
    pts = torch.randn(3, 4, 3) * 0.3
    d = torch.nn.functional.normalize(torch.randn(3, 3), dim=-1)
    code = torch.randn(3, 16)
    ep, h, gd = enc(pts, d, J, R, 20.0)
    out = net(ep, h, gd, code)
    ev = SkeletonEncoder.view_encoding(h, gd)  # explicit (R, S, 648)
    x = ep
    for i, lin in enumerate(net.trunk):
        if i == net.skip:
            x = torch.cat([x, ep], -1)
        x = torch.relu(lin(x))
    feat = net.feature(x)
    W = torch.cat([net.colour_in.weight[:, : feat.shape[-1]], net.colour_view.weight,
                   net.colour_in.weight[:, feat.shape[-1]:]], 1)
    y = torch.relu(torch.cat([feat, ev, code[:, None].expand(-1, 4, -1)], -1) @ W.T + net.colour_in.bias)
    rgb = torch.sigmoid(net.colour_out(y))
    assert torch.allclose(rgb, out.rgb, atol=1e-5)
    assert out.sigma.shape == (3, 4) and (out.sigma >= 0).all()


@pytest.mark.parametrize("arch,layers", [("paper", 8), ("small", 4)])
def test_architectures(arch, layers):
    net = ANeRFMLP(432, 648, 16, arch)
    assert len(net.trunk) == layers
    if arch == "paper":
        assert net.trunk[0].out_features == 256 and net.trunk[4].in_features == 256 + 432
    with pytest.raises(ValueError):
        ANeRFMLP(432, 648, 16, "huge")


def test_rot6d_round_trip_and_fk_matches_the_body_model():
    from mocapd.fitting.toy_body import make_toy_body

    rng = np.random.default_rng(1)
    aa = rng.normal(0, 0.4, (3, 24, 3))
    Rm = rotvec_to_rotmat_np(aa)
    R6 = rotmat_to_rot6d(torch.as_tensor(Rm))
    assert torch.allclose(rot6d_to_rotmat(R6), torch.as_tensor(Rm), atol=1e-10)
    assert np.allclose(rotmat_to_rotvec_np(Rm), aa, atol=1e-8)
    body = make_toy_body()
    trans = rng.normal(0, 0.5, (3, 3))
    scale = np.array([1.0, 0.9, 1.1])
    want = body.joints(aa.reshape(3, 72), None, trans, scale)
    Rg, X = forward_kinematics(torch.as_tensor(Rm), torch.as_tensor(body.rest_joints()), SMPL_PARENTS,
                               torch.as_tensor(trans), torch.as_tensor(scale))
    assert np.allclose(X.numpy(), want, atol=1e-8)
    G = body.global_transforms(aa.reshape(3, 72), None, trans, scale)
    Rb = G[..., :3, :3] / np.linalg.norm(G[..., :3, :1], axis=-2, keepdims=True)  # scale, if any, removed
    assert np.allclose(Rg.numpy(), Rb, atol=1e-8)


def test_volume_render_eq3():
    z = torch.linspace(1, 2, 8).expand(2, 8)
    rgb = torch.zeros(2, 8, 3)
    rgb[:, 3] = torch.tensor([1.0, 0.5, 0.0])
    sigma = torch.zeros(2, 8)
    sigma[0, 3] = 1e4  # opaque slab at sample 3
    bg = torch.tensor([[0.0, 0.0, 1.0], [0.2, 0.3, 0.4]])
    col, acc, w = volume_render(sigma, rgb, z, bg)
    assert torch.allclose(col[0], torch.tensor([1.0, 0.5, 0.0]), atol=1e-4) and acc[0] > 0.999
    assert torch.allclose(col[1], bg[1]) and acc[1] == 0  # empty ray shows the background
    # half-transparent: T_i (1 - exp(-σδ)) with δ = 1/7
    sigma2 = torch.full((1, 8), 2.0)
    _, acc2, w2 = volume_render(sigma2, torch.zeros(1, 8, 3), z[:1], None)
    a = 1 - np.exp(-2.0 / 7)
    assert abs(float(w2[0, 1]) - (1 - a) * a) < 1e-6 and abs(float(acc2[0]) - (1 - (1 - a) ** 8)) < 1e-5


def test_cylinder_bounds():
    o = torch.tensor([[0.0, 0.0, -5.0], [3.0, 0.0, -5.0], [0.0, 0.0, -5.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    c = torch.zeros(3, 3)
    up = torch.tensor([0.0, 1.0, 0.0])
    near, far, hit = cylinder_near_far(o, d, c, up, torch.full((3,), 0.5), torch.full((3,), -1.0),
                                       torch.full((3,), 1.0))
    assert hit.tolist() == [True, False, False]
    assert abs(float(near[0]) - 4.5) < 1e-5 and abs(float(far[0]) - 5.5) < 1e-5
    # a ray along the axis from below: bounded by the end caps
    near, far, hit = cylinder_near_far(torch.tensor([[0.0, -3.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]),
                                       torch.zeros(1, 3), up, torch.tensor([0.5]), torch.tensor([-1.0]),
                                       torch.tensor([1.0]))
    assert hit[0] and abs(float(near[0]) - 2.0) < 1e-5 and abs(float(far[0]) - 4.0) < 1e-5


def test_sampling():
    g = torch.Generator().manual_seed(0)
    near, far = torch.tensor([1.0, 2.0]), torch.tensor([2.0, 4.0])
    z = stratified_samples(near, far, 16, True, g)
    assert (z >= near[:, None]).all() and (z <= far[:, None]).all() and (z.diff(dim=-1) >= 0).all()
    w = torch.zeros(2, 16)
    w[:, 10] = 1.0
    zf = pdf_samples(z, w, 64, False)
    lo, hi = 0.5 * (z[:, 9] + z[:, 10]), 0.5 * (z[:, 10] + z[:, 11])
    inside = ((zf >= lo[:, None] - 1e-5) & (zf <= hi[:, None] + 1e-5)).float().mean()
    assert inside > 0.9


def test_losses():
    r0 = torch.zeros(4, 24, 6)
    r = r0.clone()
    r[:, 5, 0] = 0.05  # 0.0025 < ε: free
    assert float(pose_regulariser(r, r0, 0.01)) == 0.0
    r[:, 5, 0] = 0.2  # 0.04 − 0.01 per frame
    assert abs(float(pose_regulariser(r, r0, 0.01)) - 0.03) < 1e-6
    r[:, 0, 0] = 5.0  # root excluded
    assert abs(float(pose_regulariser(r, r0, 0.01)) - 0.03) < 1e-6
    with pytest.raises(ValueError, match="per='pose'"):
        pose_regulariser(r, r0, 0.01, per="pose")
    lin = torch.arange(6.0)[:, None] * torch.ones(6, 3)
    assert float(acceleration_prior(lin)) == 0.0
    x = lin.clone().requires_grad_(True)
    with torch.no_grad():
        x[3] += 1.0
    acceleration_prior(x, detach_neighbours=True).backward()
    assert x.grad[0].abs().sum() == 0 and x.grad[5].abs().sum() == 0 and x.grad[3].abs().sum() > 0
    # default: the true gradient of the sum (frames 1..5 are in a term that frame 3 bends; frame 0 is not)
    x.grad = None
    acceleration_prior(x).backward()
    assert x.grad[0].abs().sum() == 0 and x.grad[5].abs().sum() > 0 and x.grad[1].abs().sum() > 0
    num = torch.zeros_like(x)
    with torch.no_grad():
        for i in range(6):
            for j in range(3):
                d = torch.zeros_like(x)
                d[i, j] = 1e-3
                num[i, j] = (acceleration_prior(x + d) - acceleration_prior(x - d)) / 2e-3
    assert torch.allclose(x.grad, num, atol=1e-3)
    # the anchor sees only the change every frame shares, root and translation included
    r6 = torch.zeros(4, 24, 6)
    t0 = torch.zeros(4, 3)
    wiggle = torch.tensor([1.0, -1.0, 1.0, -1.0])[:, None, None] * torch.ones(4, 24, 6) * 0.1
    assert float(gauge_anchor(r6 + wiggle, r6, t0 + wiggle[:, 0, :3], t0)) < 1e-12
    assert abs(float(gauge_anchor(r6 + 0.1, r6, t0, t0)) - 24 * 6 * 0.01) < 1e-6
    assert abs(float(gauge_anchor(r6, r6, t0 + 0.2, t0)) - 3 * 0.04) < 1e-6


def test_background_excludes_a_person_who_stands_still():
    rng = np.random.default_rng(0)
    bg = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    imgs = np.repeat(bg[None], 9, 0).copy()
    masks = np.zeros((9, 20, 30), bool)
    for i in range(9):  # the person stands at the same spot in 6 of 9 frames, moves in 3
        x0 = 5 if i < 6 else 15 + i
        masks[i, 5:15, x0:x0 + 4] = True
        imgs[i][masks[i]] = (255, 0, 255)
    est = estimate_background(imgs, masks, dilate_px=1)
    naive = np.median(imgs, 0)
    assert np.abs(naive.astype(int) - bg).max() > 100  # the plain median keeps the person
    assert np.abs(est.astype(int) - bg)[5:15, 5:9].max() == 0
    # frames without anyone take precedence
    masks2 = masks.copy()
    masks2[:4] = False
    imgs2 = imgs.copy()
    imgs2[:4] = bg
    assert np.array_equal(estimate_background(imgs2, masks2), bg)
