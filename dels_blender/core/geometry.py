"""Epipolar geometry of a reference pixel's ray seen in a source camera (paper Sec. 3.1).

Everything is per pixel and closed form. For a reference pixel x (homogeneous, pixel-centre
convention) and the relative transform src_from_ref = (R, t), the point at depth d projects to

    p(d) = (A_xy d + B_xy) / (A_z d + B_z),   A = K_s R K_r^-1 x,   B = K_s t.

p(d) runs along a straight line from the vanishing point (d -> inf, A_xy / A_z) to the epipole
(d -> 0, B_xy / B_z). The unit direction `dir` is oriented so that moving along it decreases depth
(paper Eq. 1); it does not depend on d. A point on the line is described by its line coordinate
t = dir . p; the epipolar residual of the paper is E = t - t0, t0 = dir . p(d0) for the initial
depth d0. Depth from t (closed form):

    d(t) = (t B_z - beta) / (alpha - t A_z),   alpha = dir . A_xy,  beta = dir . B_xy.

Valid t lie strictly between t_lo (d -> inf, or -inf when the far part of the ray is behind the
source) and t_hi (d -> 0, or +inf when the near part is behind the source); residuals are clamped
into that interval so that depths stay positive and in front of the source camera.

Shapes: B batch, H, W pixels. Tensors are float32 unless noted.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

# Keep estimates this many pixels inside the valid part of the line (avoids d = 0 / d = inf).
_T_MARGIN = 1e-3


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float | None = None) -> torch.Tensor:
    """K for an image resized by (sx, sy); exact under the pixel-centre-at-0.5 convention.  K [..., 3, 3]."""
    sy = sx if sy is None else sy
    S = torch.tensor([[sx, 0, 0], [0, sy, 0], [0, 0, 1]], dtype=K.dtype, device=K.device)
    return S @ K


def pixel_grid(H: int, W: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel centres [H, W, 2] as (u, v) = (i + 0.5, j + 0.5)."""
    v, u = torch.meshgrid(torch.arange(H, device=device, dtype=dtype) + 0.5,
                          torch.arange(W, device=device, dtype=dtype) + 0.5, indexing="ij")
    return torch.stack([u, v], dim=-1)


@dataclass
class EpipolarLines:
    """Per-pixel epipolar lines of a reference view in one source view.

    A, Bv: [B, 3, H, W]; dir: [B, 2, H, W] unit; p0: [B, 2, H, W] projection of d0;
    G, den0, d0, E_lo, E_hi: [B, H, W]; valid: [B, H, W] bool (line well defined, d0 usable).
    Conversions use the residual form, well conditioned even where t0 is far off the image:
        E(d) = G (d - d0) / ((A_z d + B_z) den0),   d(E) = (G d0 + E den0 B_z) / (G - E den0 A_z)
    with G = alpha B_z - beta A_z (< 0) and den0 = A_z d0 + B_z (> 0).
    """

    A: torch.Tensor
    Bv: torch.Tensor
    dir: torch.Tensor
    p0: torch.Tensor
    G: torch.Tensor
    den0: torch.Tensor
    d0: torch.Tensor
    E_lo: torch.Tensor
    E_hi: torch.Tensor
    valid: torch.Tensor

    @property
    def shape(self):
        return self.d0.shape

    # --- conversions -------------------------------------------------------------------------
    def clamp_residual(self, E: torch.Tensor) -> torch.Tensor:
        """Keep E strictly inside the valid part of the line (depth > 0, in front of the source)."""
        return torch.minimum(torch.maximum(E, self.E_lo + _T_MARGIN), self.E_hi - _T_MARGIN)

    def _depth(self, E: torch.Tensor) -> torch.Tensor:
        Az, Bz = self.A[:, 2], self.Bv[:, 2]
        den = self.G - E * self.den0 * Az
        den = torch.where(den.abs() < 1e-30, torch.full_like(den, -1e-30), den)
        return (self.G * self.d0 + E * self.den0 * Bz) / den

    def residual_to_depth(self, E: torch.Tensor) -> torch.Tensor:
        return self._depth(self.clamp_residual(E))

    def depth_to_residual(self, depth: torch.Tensor) -> torch.Tensor:
        Az, Bz = self.A[:, 2], self.Bv[:, 2]
        den = (Az * depth + Bz) * self.den0
        den = torch.where(den.abs() < 1e-30, torch.full_like(den, 1e-30), den)
        return self.G * (depth - self.d0) / den

    def residual_to_point(self, E: torch.Tensor) -> torch.Tensor:
        """Source-image point p0 + dir * E, [B, 2, H, W] (pixel-centre convention)."""
        return self.p0 + self.dir * E.unsqueeze(1)

    def depth_interval(self, E: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """ΔD: the depth range covered by a partition of width δ centred at residual E."""
        d_near = self.residual_to_depth(E + 0.5 * delta)  # moving along dir decreases depth
        d_far = self.residual_to_depth(E - 0.5 * delta)
        return (d_far - d_near).abs()


def mean_pool2(t: torch.Tensor) -> torch.Tensor:
    """A [B, H, W] map's 2x2 means, ceil pooling (odd sizes keep their last row and column), as
    ERNet._down_line pools the line at the U-Net's lower scales."""
    return F.avg_pool2d(t.unsqueeze(1), 2, ceil_mode=True)[:, 0]


@dataclass
class LineTransfer:
    """Where the points of one source's epipolar lines land in another source's image.

    Along a reference pixel's line in source j the depth is a 1-D projective function of the residual E,
    and so is the point it projects to in source k: per pixel, (x, y) = (a + b E) / (c + e E). The
    coefficients are kept in grid_sample's normalised coordinates of source k's image (size_k), so a
    search iteration pays a few multiply-adds per sample instead of a depth and a projection.
    All fields [B, H, W]; z0 + z1 E is the depth's denominator, whose sign tells the side of source k
    the point is on."""

    ax: torch.Tensor
    bx: torch.Tensor
    ay: torch.Tensor
    by: torch.Tensor
    c: torch.Tensor
    e: torch.Tensor
    z0: torch.Tensor
    z1: torch.Tensor
    E_lo: torch.Tensor
    E_hi: torch.Tensor
    valid: torch.Tensor

    def grid(self, E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals E [B, H, W, n] on source j's lines -> (grid [B, H, W, n, 2] normalised coordinates in
        source k, in-image mask [B, H, W, n] float: a point in front of source k and inside its image; elsewhere the
        grid is only finite)."""
        f = lambda t: t.unsqueeze(-1)   # noqa: E731  [B, H, W] -> [B, H, W, 1]
        # residuals off the line's valid part take its ends' points, as EpipolarLines.clamp_residual does (the
        # depth ~0 or ~infinity): the ends' evidence, where masking them lost 0.8 points per source (Session 29)
        E = torch.clamp(E, f(self.E_lo) + _T_MARGIN, f(self.E_hi) - _T_MARGIN)
        den = torch.addcmul(f(self.c), f(self.e), E)
        ok = torch.addcmul(f(self.z0), f(self.z1), E).mul_(den) > 0
        g = torch.empty(E.shape + (2,), dtype=E.dtype, device=E.device)
        torch.addcmul(f(self.ax), f(self.bx), E, out=g[..., 0]).div_(den)
        torch.addcmul(f(self.ay), f(self.by), E, out=g[..., 1]).div_(den)
        ok &= (g.abs() < 1.0).all(-1)
        ok &= f(self.valid)
        # finite for grid_sample; the mask, not the grid, keeps the points that do not count out
        return g.nan_to_num_(0.0).clamp_(-2.0, 2.0), ok.to(E.dtype)

    def pooled(self) -> "LineTransfer":
        """The transfer of the 2x2-pooled pixels (ceil, as ERNet._down_line pools a line): the coefficients'
        means, which neighbouring pixels share up to their small differences, so that grid(pooled E) is, to
        first order, the mean of the 2x2 pixels' grids; the valid residuals and pixels all four share."""
        lo = F.max_pool2d(self.E_lo.unsqueeze(1), 2, ceil_mode=True)[:, 0]
        hi = -F.max_pool2d(-self.E_hi.unsqueeze(1), 2, ceil_mode=True)[:, 0]
        valid = -F.max_pool2d(-self.valid.unsqueeze(1).float(), 2, ceil_mode=True)[:, 0] > 0.5
        coeffs = (self.ax, self.bx, self.ay, self.by, self.c, self.e, self.z0, self.z1)
        return LineTransfer(*(mean_pool2(t) for t in coeffs), lo, hi, valid & (lo < hi))


def line_transfer(Lj: "EpipolarLines", Lk: "EpipolarLines", size_k: tuple[int, int]) -> LineTransfer:
    """The transfer from source j's lines Lj to source k's image (Lk: the same reference pixels' lines in
    source k, at the same level; size_k = (H, W) of source k's image at that level)."""
    dd = torch.float64
    Az, Bz = Lj.A[:, 2].to(dd), Lj.Bv[:, 2].to(dd)
    G, den0, d0 = Lj.G.to(dd), Lj.den0.to(dd), Lj.d0.to(dd)
    # d(E) = (P + Q E) / (R + S E) on source j's line (EpipolarLines' residual form)
    P, Q, R, S = G * d0, den0 * Bz, G, -den0 * Az
    A, Bv = Lk.A.to(dd), Lk.Bv.to(dd)
    # source k's point: (A_xy d + B_xy) / (A_z d + B_z), numerator and denominator times (R + S E)
    nx0, nx1 = A[:, 0] * P + Bv[:, 0] * R, A[:, 0] * Q + Bv[:, 0] * S
    ny0, ny1 = A[:, 1] * P + Bv[:, 1] * R, A[:, 1] * Q + Bv[:, 1] * S
    c, e = A[:, 2] * P + Bv[:, 2] * R, A[:, 2] * Q + Bv[:, 2] * S
    Hk, Wk = size_k
    # normalised coordinates: x * 2 / W - 1 (pixel-centre convention, align_corners=False)
    ax, bx = nx0 * (2.0 / Wk) - c, nx1 * (2.0 / Wk) - e
    ay, by = ny0 * (2.0 / Hk) - c, ny1 * (2.0 / Hk) - e
    # one scale per pixel keeps float32 in range at any scene scale (the map is homogeneous)
    scale = torch.stack([ax, bx, ay, by, c, e]).abs().amax(0).clamp_min(1e-300)
    zs = torch.stack([R, S]).abs().amax(0).clamp_min(1e-300)
    f = torch.float32
    return LineTransfer(*(t.div(scale).to(f) for t in (ax, bx, ay, by, c, e)), R.div(zs).to(f), S.div(zs).to(f),
                        Lj.E_lo, Lj.E_hi, Lj.valid & Lk.valid)


def relative_pose(cam_from_world_ref: torch.Tensor, cam_from_world_src: torch.Tensor) -> torch.Tensor:
    """src_from_ref [..., 4, 4]."""
    return cam_from_world_src @ torch.linalg.inv(cam_from_world_ref)


def epipolar_lines(K_ref: torch.Tensor, K_src: torch.Tensor, src_from_ref: torch.Tensor,
                   H: int, W: int, depth0: torch.Tensor) -> EpipolarLines:
    """Lines for every reference pixel.

    K_ref, K_src: [B, 3, 3] at this resolution; src_from_ref: [B, 4, 4];
    depth0: [B] or [B, H, W] initial depth (a constant per view in DELS).
    """
    B = K_ref.shape[0]
    dev = K_ref.device
    Kd = K_ref.double()
    x = pixel_grid(H, W, dev, torch.float64)  # [H, W, 2]
    xh = torch.cat([x, torch.ones_like(x[..., :1])], -1).reshape(-1, 3).T  # [3, HW]
    R = src_from_ref[:, :3, :3].double()
    t = src_from_ref[:, :3, 3].double()
    M = K_src.double() @ R @ torch.linalg.inv(Kd)  # [B, 3, 3]
    A = (M @ xh).reshape(B, 3, H, W)
    Bv = (K_src.double() @ t.unsqueeze(-1)).reshape(B, 3, 1, 1).expand(B, 3, H, W)
    # direction of increasing depth is A_xy B_z - A_z B_xy; we want decreasing depth
    g = A[:, 2:3] * Bv[:, :2] - A[:, :2] * Bv[:, 2:3]  # [B, 2, H, W]
    # hypot instead of norm(dim=1): the strided reduction was 17 ms per call at 640x480
    n = torch.hypot(g[:, 0:1], g[:, 1:2])
    dir_ = g / n.clamp_min(1e-30)
    alpha = (dir_ * A[:, :2]).sum(1)
    beta = (dir_ * Bv[:, :2]).sum(1)
    Az, Bz = A[:, 2], Bv[:, 2]
    inf = torch.full_like(alpha, float("inf"))
    # relative size of the direction vector tells degenerate lines (ray through the source centre)
    scale = torch.hypot(A[:, 0], A[:, 1]) * Bv[:, :3, :1, :1].norm(dim=1) + 1e-30
    valid = (n[:, 0] / scale > 1e-9) & ((Az > 0) | (Bz > 0))
    d0 = depth0.double()
    if d0.dim() == 1:
        d0 = d0.view(B, 1, 1).expand(B, H, W)
    # d0 must be in front of the source: A_z d0 + B_z > 0; otherwise take a valid depth
    den0 = Az * d0 + Bz
    d_lim = -Bz / torch.where(Az.abs() < 1e-300, torch.full_like(Az, 1e-300), Az)
    d0_fixed = torch.where(Az > 0, torch.maximum(d0, 2.0 * d_lim), 0.5 * d_lim)
    d0 = torch.where(den0 > 0, d0, d0_fixed)
    valid = valid & (d0 > 0) & torch.isfinite(d0)
    d0 = torch.where(valid, d0, torch.ones_like(d0))
    den0 = Az * d0 + Bz
    G = alpha * Bz - beta * Az
    # E at d -> inf (lower end) and d -> 0 (upper end) when those ends are in front of the source
    E_lo = torch.where(Az > 0, G / (Az * den0).clamp_min(1e-300), -inf)
    E_hi = torch.where(Bz > 0, -G * d0 / (Bz * den0).clamp_min(1e-300), inf)
    p0 = (A[:, :2] * d0.unsqueeze(1) + Bv[:, :2]) / den0.unsqueeze(1)
    p0 = torch.where(valid.unsqueeze(1), p0, torch.zeros_like(p0))
    f = torch.float32
    return EpipolarLines(A=A.to(f), Bv=Bv.to(f).contiguous(), dir=dir_.to(f), p0=p0.to(f), G=G.to(f),
                         den0=den0.to(f), d0=d0.to(f), E_lo=E_lo.to(f), E_hi=E_hi.to(f), valid=valid)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points [B, 3, H, W] from depth [B, H, W] and K [B, 3, 3]."""
    B, H, W = depth.shape
    x = pixel_grid(H, W, depth.device, depth.dtype)
    xh = torch.cat([x, torch.ones_like(x[..., :1])], -1).reshape(-1, 3).T
    rays = (torch.linalg.inv(K) @ xh).reshape(B, 3, H, W)
    return rays * depth.unsqueeze(1)


def project(points_cam: torch.Tensor, K: torch.Tensor, src_from_ref: torch.Tensor):
    """Project reference-camera points [B, 3, H, W] into a source: (uv [B, 2, H, W], z [B, H, W])."""
    B, _, H, W = points_cam.shape
    P = points_cam.reshape(B, 3, -1)
    Xs = src_from_ref[:, :3, :3] @ P + src_from_ref[:, :3, 3:]
    uvw = K @ Xs
    z = uvw[:, 2]
    uv = uvw[:, :2] / z.unsqueeze(1).clamp_min(1e-12)
    return uv.reshape(B, 2, H, W), z.reshape(B, H, W)
