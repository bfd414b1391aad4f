"""EWA projection of 3D Gaussians into pinhole cameras (3DGS / gsplat conventions), in PyTorch, and the
constants the backends share.

`project` is the `torch` backend's projection: its gradients (to means, quats, scales, viewmats, Ks)
come from autograd. The `cpu` backend projects with its own fused C++ version (`cpu_backend.project`,
hand-written backward, no gradient to viewmats or Ks) and uses this one only when viewmats or Ks need
gradients (see `rasterize.rasterize`); `gsplat` projects in its own CUDA kernels and takes only the eps2d
from here. The constants below are the 3DGS constants; each says why it has its value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

EPS2D = 0.3  # default low-pass dilation added to every 2D covariance (px^2): each splat covers >= ~1 pixel
ALPHA_MIN = 1.0 / 255.0  # a Gaussian is skipped at a pixel below this alpha (invisible in 8-bit)
ALPHA_MAX = 0.99  # alpha clamp (3DGS): transmittance never reaches 0, so backward can divide by 1 - alpha
T_MIN = 1e-4  # a pixel stops compositing once its transmittance would fall to this
EXTENT_MAX = 3.33  # footprint cap in standard deviations; exp(-3.33^2 / 2) ~= ALPHA_MIN at opacity 1
FRUSTUM_SLACK = (
    0.3  # Jacobian x/z, y/z clamped to the frustum widened by 30% (3DGS): far-off splats stay sane
)
RADIUS_MAX = float(1 << 20)  # px; keeps int32 radii finite for splats at the near plane (covers any image)
TILE_SIZE = 16  # pixels per tile side (gsplat's default)


@dataclass
class Projected:
    """Per-camera 2D Gaussians. Culled Gaussians have radii == 0 and are never rasterized."""

    means2d: Tensor  # [B, N, 2] pixel coordinates of the projected centre
    conics: Tensor  # [B, N, 3] upper triangle (a, b, c) of the inverse 2D covariance
    depths: Tensor  # [B, N] view-space z (sort key and the depth that gets composited)
    radii: Tensor  # [B, N, 2] int32 half-extent of the footprint box in pixels, 0 = culled
    opacities: Tensor  # [B, N] opacity per camera (the input opacity broadcast)


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] from quaternions [..., 4] (w, x, y, z; normalized here)."""
    w, x, y, z = torch.unbind(quats / quats.norm(dim=-1, keepdim=True), dim=-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(quats.shape[:-1] + (3, 3))


def covariances(quats: Tensor, scales: Tensor) -> Tensor:
    """World-space covariances [N, 3, 3] = R diag(s^2) R^T from quats [N, 4] and scales [N, 3]."""
    m = quat_to_rotmat(quats) * scales[..., None, :]  # R S
    return m @ m.transpose(-1, -2)


def extent_sigmas(opacities: Tensor) -> Tensor:
    """Footprint half-size in standard deviations: where opacity * exp(-k^2/2) falls to ALPHA_MIN.

    Outside this ellipse every pixel has alpha < ALPHA_MIN, so bounding boxes built from it drop nothing
    the compositing rule would keep (gsplat uses the same opacity-aware extent on CUDA).
    """
    ratio = (opacities / ALPHA_MIN).clamp(min=1.0)
    return torch.sqrt(2.0 * torch.log(ratio)).clamp(max=EXTENT_MAX)


def project(
    means: Tensor,  # [N, 3] world
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3] linear
    opacities: Tensor,  # [N]
    viewmats: Tensor,  # [B, 4, 4] world-to-camera, OpenCV axes (x right, y down, z forward)
    Ks: Tensor,  # [B, 3, 3]
    width: int,
    height: int,
    near_plane: float = 0.01,
    eps2d: float = EPS2D,  # low-pass dilation (px^2) added to each 2D covariance
) -> Projected:
    """Project Gaussians into B cameras with the EWA splatting approximation (Zwicker et al. 2001)."""
    rot, trans = viewmats[:, None, :3, :3], viewmats[:, None, :3, 3]  # [B, 1, 3, 3], [B, 1, 3]
    means_c = (rot @ means[None, :, :, None]).squeeze(-1) + trans  # [B, N, 3]
    cov_c = rot @ covariances(quats, scales)[None] @ rot.transpose(-1, -2)  # [B, N, 3, 3]

    x, y, z = means_c.unbind(-1)
    in_front = z > near_plane
    z_safe = torch.where(in_front, z, torch.ones_like(z))  # culled ones must not produce inf/NaN grads
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [B, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    means2d = torch.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], dim=-1)  # [B, N, 2]

    # Jacobian of the perspective map at the (frustum-clamped) mean.
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_x_hi, lim_x_lo = (width - cx) / fx + FRUSTUM_SLACK * tan_x, cx / fx + FRUSTUM_SLACK * tan_x
    lim_y_hi, lim_y_lo = (height - cy) / fy + FRUSTUM_SLACK * tan_y, cy / fy + FRUSTUM_SLACK * tan_y
    tx = z_safe * torch.minimum(torch.maximum(x / z_safe, -lim_x_lo), lim_x_hi)
    ty = z_safe * torch.minimum(torch.maximum(y / z_safe, -lim_y_lo), lim_y_hi)
    zeros = torch.zeros_like(z_safe)
    jac = torch.stack(
        [fx / z_safe, zeros, -fx * tx / z_safe**2, zeros, fy / z_safe, -fy * ty / z_safe**2], dim=-1
    ).reshape(z.shape + (2, 3))  # [B, N, 2, 3]
    cov2d = jac @ cov_c @ jac.transpose(-1, -2)  # [B, N, 2, 2]
    ca = cov2d[..., 0, 0] + eps2d
    cb = 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0])
    cc = cov2d[..., 1, 1] + eps2d
    det = ca * cc - cb * cb
    det_safe = det.clamp(min=1e-10)
    conics = torch.stack([cc / det_safe, -cb / det_safe, ca / det_safe], dim=-1)  # [B, N, 3]

    opac_b = opacities[None].expand(z.shape)  # [B, N]
    with torch.no_grad():
        k = extent_sigmas(opac_b)
        radii = torch.stack([torch.ceil(k * ca.sqrt()), torch.ceil(k * cc.sqrt())], dim=-1)
        radii = radii.nan_to_num(0.0).clamp(max=RADIUS_MAX)  # culled ones may be inf/NaN here
        visible = in_front & (det > 0) & (opac_b >= ALPHA_MIN)
        on_image = (
            (means2d[..., 0] + radii[..., 0] > 0)
            & (means2d[..., 0] - radii[..., 0] < width)
            & (means2d[..., 1] + radii[..., 1] > 0)
            & (means2d[..., 1] - radii[..., 1] < height)
        )
        keep = visible & on_image & (radii > 0).all(-1)
        radii = torch.where(keep[..., None], radii, torch.zeros_like(radii)).to(torch.int32)
    return Projected(means2d=means2d, conics=conics, depths=z, radii=radii, opacities=opac_b)


def tile_grid(width: int, height: int, tile_size: int = TILE_SIZE) -> tuple[int, int]:
    """(tiles_x, tiles_y) covering the image."""
    return math.ceil(width / tile_size), math.ceil(height / tile_size)
