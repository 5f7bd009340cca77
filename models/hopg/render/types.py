"""Inputs, outputs and constants of the 2D Gaussian (surfel) splatting renderer.

Shapes follow gsplat's docstring style: ``V`` views, ``N`` splats, ``C`` feature
channels, ``L`` labels, ``H``/``W`` image height/width.

Conventions: metres; OpenCV cameras (x right, y down, z forward); pixel (row i,
column j) is sampled at the image point (x=j, y=i), i.e. OpenCV's integer pixel
centres; depth is camera z in metres and 0 means "no hit".
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

#: Alpha below this is skipped (2DGS / 3DGS rasteriser rule).
ALPHA_MIN: float = 1.0 / 255.0
#: Alpha is clamped to this so transmittance never reaches exactly 0 (2DGS).
ALPHA_MAX: float = 0.99
#: Variance (px^2) of the 2DGS screen-space low-pass Gaussian, sigma = sqrt(2)/2 px: the rule of
#: 2DGS and of gsplat's kernel, and the default of every render (``RenderInputs.lowpass_var``).
LOWPASS_VAR: float = 0.5
#: The low-pass variance (px^2) of antialiased renders (``render(..., antialias=True)``). With the
#: mass-keeping compensation the disk's only job is to let a sub-pixel splat reach a pixel centre
#: (sigma 0.32 px: 8 % of its peak at the farthest point, 0.71 px away), and a narrower disk spills
#: less past silhouettes: on the benchmark torus the first pixel outside renders at alpha 0.21 against
#: 0.44 with 0.5 (true coverage 0.095), and the object's drift from exact inputs is 0.88 mm against
#: 1.35 (0.2: 1.09, 0.05: 0.76); RESULTS.md, 2026-12-20 07:55.
ANTIALIAS_LOWPASS_VAR: float = 0.1
#: Pairs whose ray meets the splat plane at |cos| below this use the low-pass
#: branch: there the ray-plane hit is ill-conditioned (d(u,v)/dparams ~ 1/cos)
#: and the surfel is a sub-pixel sliver anyway. Not in 2DGS; keeps edge-on
#: splats' gradients bounded.
GRAZING_COS: float = 1e-3
#: Accumulated alpha below this counts as "no hit" (depths reported as 0).
HIT_EPS: float = 1e-6
#: Epsilon in the PGSR depth denominator.
PGSR_EPS: float = 1e-8
#: Default label set: 0 background, 1 left hand, 2 right hand, 3 object.
NUM_LABELS: int = 4


@dataclass
class RenderInputs:
    """Validated, backend-independent renderer inputs.

    Attributes:
        means: Splat centres in world frame. [N, 3]
        quats: Unit quaternions (wxyz), already normalised. [N, 4]
        scales: Tangent-axis standard deviations (metres). [N, 2]
        opacities: Per-view opacities in [0, 1] (a [N] input is expanded, not copied; per view
            with the low-pass compensation of ``geometry.lowpass_compensation``). [V, N]
        colors: Per-view features. [V, N, C] (a [N, C] input is expanded, not copied)
        labels: Integer labels in [0, num_labels). [N]
        world_to_cam: World-to-camera rigid transforms (R|t). [V, 4, 4]
        K: Pinhole intrinsics in pixels. [V, 3, 3]
        background: Per-view background feature. [V, C]
        width, height: Image size in pixels.
        near, far: Clip distances (metres) on camera z; also set the 2DGS
            distortion depth mapping.
        num_labels: Number of label channels rendered into ``label_alpha``.
        backdrop: Raw sums of splats lying behind every input splat (a static
            background), composited under the inputs' transmittance before
            finalising; layout as :func:`composite.composite`'s output. [V, H, W, D] or None
        lowpass_var: Variance (px^2) of the screen-space low-pass Gaussian that a splat's
            footprint never falls below (2DGS: 0.5).
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colors: Tensor
    labels: Tensor
    world_to_cam: Tensor
    K: Tensor
    background: Tensor
    width: int
    height: int
    near: float
    far: float
    num_labels: int
    backdrop: Tensor | None = None
    lowpass_var: float = LOWPASS_VAR

    @property
    def num_views(self) -> int:
        return int(self.world_to_cam.shape[0])

    @property
    def num_splats(self) -> int:
        return int(self.means.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.colors.shape[-1])


@dataclass
class RenderOutput:
    """Per-view render results (all differentiable except ``visible``).

    Attributes:
        color: Composited features over the background. [V, H, W, C]
        alpha: Accumulated opacity 1 - T. [V, H, W]
        depth: Expected depth sum(w_i z_i) / sum(w_i), z_i the ray-splat
            intersection depth; 0 where alpha < HIT_EPS. [V, H, W]
        median_depth: Depth of the last splat passed while transmittance is still
            > 0.5 (2DGS rule; for pixels whose alpha never reaches 0.5 this is the
            last contributing splat); 0 where nothing contributes. [V, H, W]
        pgsr_depth: PGSR unbiased depth sum(w_i d_i) / (sum(w_i |n_i . r|) + eps),
            d_i = |n_i . mu_i| the camera-to-plane distance of splat i and
            r = K^-1 (x, y, 1) the pixel ray with unit z (so the result is camera z);
            0 where alpha < HIT_EPS. [V, H, W]
        normals: Blended splat normals sum(w_i n_i) in the camera frame, each n_i
            flipped to face the camera; not renormalised. [V, H, W, 3]
        distortion: 2DGS depth distortion sum_{i>j} w_i w_j (m_i - m_j)^2 with
            m = far / (far - near) * (1 - near / z). [V, H, W]
        label_alpha: Accumulated opacity per label; sums to ``alpha``. [V, H, W, L]
        visible: Whether splat n can touch view v's image (not culled). [V, N]
    """

    color: Tensor
    alpha: Tensor
    depth: Tensor
    median_depth: Tensor
    pgsr_depth: Tensor
    normals: Tensor
    distortion: Tensor
    label_alpha: Tensor
    visible: Tensor

    def as_dict(self) -> dict[str, Tensor]:
        """Field name -> tensor, handy for tests and logging."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def prepare_inputs(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    labels: Tensor | None,
    world_to_cam: Tensor,
    K: Tensor,
    width: int,
    height: int,
    background: Tensor | float | None = None,
    near: float = 0.01,
    far: float = 100.0,
    num_labels: int = NUM_LABELS,
    backdrop: Tensor | None = None,
) -> RenderInputs:
    """Check shapes/dtypes once so every backend can trust its inputs.

    Quaternions are normalised here (differentiably), [N, C] colours are expanded
    to [V, N, C], and the background is broadcast to [V, C].
    """
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be [N, 3], got {tuple(means.shape)}")
    n = means.shape[0]
    _expect(quats, (n, 4), "quats")
    _expect(scales, (n, 2), "scales")
    if world_to_cam.ndim != 3 or world_to_cam.shape[1:] != (4, 4):
        raise ValueError(f"world_to_cam must be [V, 4, 4], got {tuple(world_to_cam.shape)}")
    v = world_to_cam.shape[0]
    _expect(K, (v, 3, 3), "K")
    if opacities.ndim == 1 and opacities.shape[0] == n:
        opacities = opacities.unsqueeze(0).expand(v, n)
    elif tuple(opacities.shape) != (v, n):
        raise ValueError(f"opacities must be [N] or [V, N], got {tuple(opacities.shape)}")
    if colors.ndim == 2 and colors.shape[0] == n:
        colors = colors.unsqueeze(0).expand(v, n, colors.shape[1])
    elif not (colors.ndim == 3 and colors.shape[:2] == (v, n)):
        raise ValueError(f"colors must be [N, C] or [V, N, C], got {tuple(colors.shape)}")
    c = colors.shape[-1]
    if labels is None:
        labels = torch.zeros(n, dtype=torch.int64, device=means.device)
    _expect(labels, (n,), "labels")
    if labels.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8):
        raise TypeError(f"labels must be an integer tensor, got {labels.dtype}")
    labels = labels.long()
    if n > 0 and (int(labels.min()) < 0 or int(labels.max()) >= num_labels):
        raise ValueError(f"labels must lie in [0, {num_labels})")
    if not (0.0 < near < far):
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    dtype, device = means.dtype, means.device
    if background is None:
        background = torch.zeros(v, c, dtype=dtype, device=device)
    elif not isinstance(background, Tensor):
        background = torch.full((v, c), float(background), dtype=dtype, device=device)
    elif background.ndim <= 1:
        background = background.to(dtype=dtype, device=device).expand(v, c)
    else:
        _expect(background, (v, c), "background")
    if backdrop is not None:
        _expect(backdrop, (v, int(height), int(width), c + 3 + num_labels + 1 + 5), "backdrop")
    quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return RenderInputs(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opacities,
        colors=colors,
        labels=labels,
        world_to_cam=world_to_cam.to(dtype),
        K=K.to(dtype),
        background=background,
        width=int(width),
        height=int(height),
        near=float(near),
        far=float(far),
        num_labels=int(num_labels),
        backdrop=backdrop,
    )


def _expect(t: Tensor, shape: tuple[int, ...], name: str) -> None:
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(t.shape)}")
