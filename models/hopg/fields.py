"""Rigid 2D Gaussian fields: the object (canonical splats + per-frame poses) and the background.

Surfel convention (as the renderer): the quaternion's local x/y are the tangent axes, local z
the normal. Object splats carry label 3, background splats label 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .appearance import Appearance, ShadingInputs, light_albedo, logit, make_appearance
from .rigid import frame_from_normals, matrix_to_quat, quat_multiply, quat_to_matrix, se3_exp
from .sh import fibonacci_sphere

OBJECT_LABEL, BACKGROUND_LABEL = 3, 0


@dataclass
class Splats:
    """World-frame splats of one frame, ready for ``render``.

    Attributes: means [N, 3], quats [N, 4] wxyz, scales [N, 2], opacities [N],
    colors [V, N, 3] linear, labels [N] int64, albedo [N, 3] linear or None: the reflectance a
    key light (``sun.SunLight``) multiplies, for parts whose appearance separates it.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colors: Tensor
    labels: Tensor
    albedo: Tensor | None = None

    @staticmethod
    def cat(parts: list["Splats"]) -> "Splats":
        cols = [torch.cat([getattr(p, f) for p in parts], dim=1 if f == "colors" else 0)
                for f in ("means", "quats", "scales", "opacities", "colors", "labels")]
        albedo = None
        if any(p.albedo is not None for p in parts):  # parts without one reflect no key light
            albedo = torch.cat([p.albedo if p.albedo is not None else p.means.new_zeros(len(p.means), 3)
                                for p in parts])
        return Splats(*cols, albedo)


def nearest_neighbour_spacing(points: Tensor, k: int = 3, chunk: int = 4096) -> Tensor:
    """Mean distance to the k nearest other points. [N] (points [N, 3])"""
    out = []
    for i in range(0, len(points), chunk):
        d = torch.cdist(points[i:i + chunk], points)
        out.append(d.topk(k + 1, largest=False).values[:, 1:].mean(-1))
    return torch.cat(out)


class ObjectField(nn.Module):
    """Canonical object Gaussians + per-frame rigid pose refinement.

    The pose of frame f is ``T_f = T0_f @ exp(xi_f)``, xi_f = (pose_rotation_f, pose_translation_f):
    a right-multiplied se(3) delta, so the refinement rotates about the object's own origin.

    Args:
        points: Canonical point cloud. [N, 3]
        normals: Canonical normals (become the surfels' z axes). [N, 3]
        colours: Linear colours in (0, 1) -> initial albedo / SH DC. [N, 3]
        initial_poses: Given or tracked object_to_world poses. [F, 4, 4] float64
        appearance: "decomposed" (HOPG) or "baseline" (3DGS SH colour).
        sh_degree: Transfer/light degree for "decomposed", colour degree for "baseline".
        scale_factor: Initial tangent sigma as a multiple of the point spacing.
    """

    def __init__(self, points: Tensor, normals: Tensor, colours: Tensor, initial_poses: Tensor,
                 appearance: str = "decomposed", sh_degree: int | None = None, scale_factor: float = 0.7,
                 opacity: float = 0.9) -> None:
        super().__init__()
        dt, dev = points.dtype, points.device
        n = len(points)
        self.means = nn.Parameter(points.clone())
        self.quats = nn.Parameter(matrix_to_quat(frame_from_normals(normals)))
        spacing = nearest_neighbour_spacing(points).clamp_min(1e-5)
        self.log_scales = nn.Parameter(torch.log(scale_factor * spacing)[:, None].expand(n, 2).clone())
        self.opacity_logit = nn.Parameter(torch.full((n,), float(logit(torch.tensor(opacity))), dtype=dt, device=dev))
        self.register_buffer("initial_poses", initial_poses.to(torch.float64).clone())
        self.pose_rotation = nn.Parameter(torch.zeros(len(initial_poses), 3, dtype=dt, device=dev))
        self.pose_translation = nn.Parameter(torch.zeros(len(initial_poses), 3, dtype=dt, device=dev))
        self.appearance: Appearance = make_appearance(appearance, colours, sh_degree)

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[0]

    @property
    def num_frames(self) -> int:
        return self.initial_poses.shape[0]

    def scales(self) -> Tensor:
        """Tangent standard deviations, metres. [N, 2]"""
        return torch.exp(self.log_scales)

    def opacities(self) -> Tensor:
        """Opacities in (0, 1). [N]"""
        return torch.sigmoid(self.opacity_logit)

    def poses(self, frames: Tensor | None = None) -> Tensor:
        """Refined object_to_world poses (field dtype). [B, 4, 4] (all frames if None)"""
        if frames is None:
            frames = torch.arange(self.num_frames, device=self.pose_rotation.device)
        base = self.initial_poses[frames].to(self.pose_rotation.dtype)
        xi = torch.cat([self.pose_rotation[frames], self.pose_translation[frames]], dim=-1)
        return base @ se3_exp(xi)

    def splats(self, frame: int, camera_centres: Tensor) -> Splats:
        """World-frame splats with per-view colours for one frame."""
        pose = self.poses(torch.tensor([frame], device=self.pose_rotation.device))[0]
        R, t = pose[:3, :3], pose[:3, 3]
        means = self.means @ R.T + t
        q_local = self.quats / self.quats.norm(dim=-1, keepdim=True)
        quats = quat_multiply(matrix_to_quat(R)[None].expand_as(q_local), q_local)
        rotations = R @ quat_to_matrix(q_local)
        colours = self.appearance(ShadingInputs(means, rotations, R, camera_centres))
        labels = torch.full((self.num_gaussians,), OBJECT_LABEL, dtype=torch.int64, device=means.device)
        return Splats(means, quats, self.scales(), self.opacities(), colours, labels, light_albedo(self.appearance))

    def reflectance_splats(self, frame: int, n_views: int) -> Splats:
        """Splats coloured by the view-independent reflectance (albedo), for albedo renders."""
        pose = self.poses(torch.tensor([frame], device=self.pose_rotation.device))[0]
        R, t = pose[:3, :3], pose[:3, 3]
        q_local = self.quats / self.quats.norm(dim=-1, keepdim=True)
        quats = quat_multiply(matrix_to_quat(R)[None].expand_as(q_local), q_local)
        colours = self.appearance.reflectance()[None].expand(n_views, -1, -1)
        labels = torch.full((self.num_gaussians,), OBJECT_LABEL, dtype=torch.int64, device=self.means.device)
        return Splats(self.means @ R.T + t, quats, self.scales(), self.opacities(), colours, labels)

    @torch.no_grad()
    def prune(self, min_opacity: float = 0.05) -> int:
        """Drop splats with opacity below ``min_opacity``; returns how many were removed.

        Parameters are replaced, so an optimiser must be rebuilt afterwards.
        """
        keep = self.opacities() >= min_opacity
        removed = int((~keep).sum())
        if removed:
            self._select(keep)
        return removed

    @torch.no_grad()
    def split(self, chosen: Tensor, generator: torch.Generator | None = None) -> int:
        """Replace each chosen splat by two (3DGS's split, on the surfel's tangent plane): the
        children sit at samples of the parent's tangent Gaussian, with 1/1.6 its scales and its
        orientation, opacity and appearance. Returns how many splats were added.

        Parameters are replaced, so an optimiser must be rebuilt afterwards.

        Args:
            chosen: Splats to split: a bool mask [N] or indices.
            generator: For the children's positions (reproducible densification).
        """
        idx = torch.arange(self.num_gaussians, device=self.means.device)[chosen]
        if len(idx) == 0:
            return 0
        keep = torch.ones(self.num_gaussians, dtype=torch.bool, device=self.means.device)
        keep[idx] = False
        rows = torch.cat([torch.nonzero(keep)[:, 0], idx, idx])
        tangents = quat_to_matrix(self.quats[idx] / self.quats[idx].norm(dim=-1, keepdim=True))[..., :2]  # [K, 3, 2]
        sigma = self.scales()[idx]
        self._select(rows)
        k = len(idx)
        noise = torch.randn(2 * k, 2, generator=generator, dtype=self.means.dtype).to(self.means.device)
        offsets = torch.einsum("kij,kj->ki", tangents.repeat(2, 1, 1), noise * sigma.repeat(2, 1))
        self.means[-2 * k:] += offsets
        self.log_scales[-2 * k:] -= math.log(1.6)
        return k

    def _select(self, rows: Tensor) -> None:
        for name in ("means", "quats", "log_scales", "opacity_logit"):
            setattr(self, name, nn.Parameter(getattr(self, name).detach()[rows].clone()))
        self.appearance.select(rows)


class BackgroundField(nn.Module):
    """Static background: Gaussians on a large sphere facing its centre, learned colours.

    With fixed geometry (``learn_scales=False``, the default) the background is a backdrop: every
    one of its splats lies behind everything inside the sphere, so for a camera its image is a
    fixed sparse weighted sum of the splat colours, composited under the foreground's
    transmittance. :meth:`backdrop` builds those weights once per camera (with the tile backend's
    own alphas) and reuses them, which removes the background from every later render: it was
    ~94 % of a HOPG step (benchmarks/hopg.py).

    ``blend``: how the sphere's splats mix at a pixel.

    * ``"normalised"`` (the backdrop's default): each pixel takes the Gaussian-weighted mean of
      the splats over it (``tile.static_backdrop(order_independent=True)``). The splats lie at
      one depth, so their front-to-back order changes from camera to camera without meaning
      anything; composited, each pixel shows mostly its front splat, training views fit that
      patchwork, and a held-out view, ordering the splats differently, sees splats that were
      hidden. On the benchmark job's capture (fit alone, 300 steps, 1000 splats) held-out
      background PSNR rose from 31.9 dB (composited, overlap 0.8) to 41.8 dB (normalised,
      overlap 2.0, on its grid) (RESULTS.md, 2026-12-20 01:56).
    * ``"composited"``: front-to-back alpha compositing like every other splat; needed when the
      splats are rendered with the rest (``learn_scales`` or the gsplat backend).

    Args:
        centre: Sphere centre, world frame. [3]
        radius: Sphere radius, metres (large against the capture volume).
        count: Number of splats (Fibonacci spiral).
        colour: Initial linear colour.
        overlap: Splat standard deviation as a fraction of the splat spacing (default: 2.0
            normalised, wide kernels that interpolate smoothly; 0.8 composited, which fills the
            sphere without each pixel averaging many opaque splats).
        learn_scales: Optimise the splat sizes too (then every render includes the splats).
        neighbours: Nearest splats on the sphere that :meth:`smoothness` ties each splat to.
        blend: "normalised" or "composited" (default: normalised unless ``learn_scales``).
        grid_step: Pixel step of the grid the normalised blend is evaluated on, then bilinearly
            upsampled (None: :meth:`grid_step_for`; 1: every pixel). Its kernels are tens of
            pixels wide, so a 4-px grid changes the image by < 3e-3 and costs 1/16 of the pairs:
            ~100 splats reach each pixel at overlap 2.0.
    """

    def __init__(self, centre: Tensor, radius: float = 10.0, count: int = 2000, colour: float = 0.3,
                 overlap: float | None = None, learn_scales: bool = False, neighbours: int = 6,
                 blend: str | None = None, grid_step: int | None = None) -> None:
        super().__init__()
        blend = blend or ("composited" if learn_scales else "normalised")
        if blend not in ("normalised", "composited"):
            raise ValueError(f"background blend must be 'normalised' or 'composited', got {blend!r}")
        if blend == "normalised" and learn_scales:
            raise ValueError("a normalised background blend needs fixed splat sizes (learn_scales=False): "
                             "it exists only as a precomputed backdrop")
        self.blend, self.radius, self.grid_step = blend, radius, grid_step
        overlap = overlap if overlap is not None else (2.0 if blend == "normalised" else 0.8)
        dt, dev = centre.dtype, centre.device
        dirs = fibonacci_sphere(count, dtype=dt, device=dev)
        self.register_buffer("means", centre + radius * dirs)
        self.register_buffer("quats", matrix_to_quat(frame_from_normals(-dirs)))
        sigma = overlap * radius * math.sqrt(4 * math.pi / count)
        log_scales = torch.full((count, 2), math.log(sigma), dtype=dt, device=dev)
        if learn_scales:
            self.log_scales = nn.Parameter(log_scales)
        else:
            self.register_buffer("log_scales", log_scales)
        self.colour_logit = nn.Parameter(torch.full((count, 3), float(logit(torch.tensor(colour))), dtype=dt, device=dev))
        # Derived from the geometry, so not part of the state dict (older checkpoints load).
        k = min(neighbours, count - 1)
        self.register_buffer("neighbours", (dirs @ dirs.T).topk(k + 1, dim=1).indices[:, 1:], persistent=False)
        self._backdrops: dict[tuple, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
        self._operators: dict[tuple, tuple] = {}

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[0]

    @property
    def static(self) -> bool:
        """True when the geometry is fixed, so :meth:`backdrop` applies."""
        return not isinstance(self.log_scales, nn.Parameter)

    def colours(self) -> Tensor:
        """Linear colours. [N, 3]"""
        return torch.sigmoid(self.colour_logit)

    def smoothness(self) -> Tensor:
        """Mean squared linear-colour difference between each splat and its sphere neighbours.

        Most of the sphere is seen by few training views and part of it by none (the top of the
        lowest camera's view, say); without this prior those splats keep their initial colour and
        a held-out view shows them as blotches (held-out background 28.5 dB against 43.7 dB in
        the training views on the benchmark capture; 34.8 dB with weight 0.1). Adam scales each
        splat's step, so unseen splats follow their neighbours even under a small weight.
        """
        c = self.colours()
        if self.neighbours.numel() == 0:
            return c.sum() * 0.0
        return ((c[:, None] - c[self.neighbours]) ** 2).sum(-1).mean()

    def splats(self, n_views: int) -> Splats:
        """The background's splats (opaque), colours broadcast to V views."""
        n = self.num_gaussians
        return Splats(self.means, self.quats, torch.exp(self.log_scales),
                      torch.full((n,), 0.99, dtype=self.means.dtype, device=self.means.device),
                      self.colours()[None].expand(n_views, n, 3),
                      torch.full((n,), BACKGROUND_LABEL, dtype=torch.int64, device=self.means.device))

    def grid_step_for(self, K: Tensor) -> int:
        """The normalised blend's grid step for a camera: a power of two, about an eighth of the
        splats' width in pixels (at most 8); 1 for the composited blend, which is exact per pixel."""
        if self.grid_step is not None:
            return self.grid_step
        if self.blend != "normalised":
            return 1
        sigma_px = float(torch.exp(self.log_scales.detach()).min()) / self.radius * float(K[:2, :2].diagonal().min())
        return 1 << int(min(3, max(0, math.floor(math.log2(max(sigma_px / 8.0, 1.0))))))

    def _view_backdrop(self, world_to_cam: Tensor, K: Tensor, width: int, height: int, num_labels: int):
        """Cached ``static_backdrop`` of one camera on its grid: (pixel, splat, weight, constant, step)."""
        from .render.tile import static_backdrop
        from .render.types import prepare_inputs

        key = (width, height, num_labels, tuple(world_to_cam.detach().cpu().double().flatten().tolist()),
               tuple(K.detach().cpu().double().flatten().tolist()))
        if key not in self._backdrops:
            step = self.grid_step_for(K)
            K_grid = K.detach().clone()
            margin = int(step > 1)  # one grid pixel beyond each image edge, so no fine pixel extrapolates
            if step > 1:  # grid pixel (X, Y) is the centre of the step x step block it stands for
                K_grid[:2] /= step
                K_grid[:2, 2] += margin - (step - 1) / (2 * step)
            s = self.splats(1)
            inp = prepare_inputs(s.means, s.quats, s.scales, s.opacities, s.colors[0].detach(), s.labels,
                                 world_to_cam[None].detach(), K_grid[None], -(-width // step) + 2 * margin,
                                 -(-height // step) + 2 * margin, num_labels=num_labels)
            self._backdrops[key] = (*static_backdrop(inp, order_independent=self.blend == "normalised"), step)
        return self._backdrops[key]

    def _view_operator(self, world_to_cam: Tensor, K: Tensor, width: int, height: int, num_labels: int):
        """Cached per camera: the colour operator (grid pixels x splats weights, sparse) and the
        colour-free raw sums already at image resolution, so a render costs one sparse product
        and the upsampling of three channels (profile: the per-call scatter and the upsampling of
        all channels were 7 % of a cpu-profile step)."""
        key = (width, height, num_labels, tuple(world_to_cam.detach().cpu().double().flatten().tolist()),
               tuple(K.detach().cpu().double().flatten().tolist()))
        if key not in self._operators:
            pixel, splat, weight, constant, step = self._view_backdrop(world_to_cam, K, width, height, num_labels)
            h, w = constant.shape[1:3]
            weights = _SparseRows(pixel, splat, weight, (h * w, self.num_gaussians))
            self._operators[key] = (weights, _upsample(constant[0], step, width, height), (h, w, step))
        return self._operators[key]

    def backdrop(self, world_to_cam: Tensor, K: Tensor, width: int, height: int, num_labels: int = 4) -> Tensor:
        """Raw sums of the background alone in V views, for ``render(..., backdrop=...)``:
        [V, H, W, 3 + 3 + L + 1 + 5], differentiable in the colours. Needs :attr:`static`."""
        if not self.static:
            raise RuntimeError("backdrop() needs fixed background geometry (learn_scales=False)")
        colours = self.colours()
        maps = []
        for v in range(len(world_to_cam)):
            weights, constant, (h, w, step) = self._view_operator(world_to_cam[v], K[v], width, height, num_labels)
            colour = _upsample(weights.apply(colours).reshape(h, w, 3), step, width, height)
            maps.append(torch.cat([colour, constant], dim=-1))
        return torch.stack(maps)


def _upsample(grid: Tensor, step: int, width: int, height: int) -> Tensor:
    """A backdrop grid [h, w, C] at image resolution [H, W, C] (bilinear; drops the one-pixel margin)."""
    if step == 1:
        return grid
    # align_corners=False puts grid pixel X at the fine block centre step X + (step - 1) / 2
    fine = torch.nn.functional.interpolate(grid.permute(2, 0, 1)[None], scale_factor=step, mode="bilinear",
                                           align_corners=False)[0].permute(1, 2, 0)
    return fine[step:step + height, step:step + width]


class _SparseRows:
    """A fixed sparse matrix W [R, N] (rows from (row, col, value) triples) applied to x [N, C] as
    W @ x, differentiable in x; W and W^T kept in CSR so forward and backward are one product each."""

    def __init__(self, rows: Tensor, cols: Tensor, values: Tensor, shape: tuple[int, int]) -> None:
        import warnings

        with warnings.catch_warnings():  # "sparse CSR support is in beta": matmul with a dense matrix is all we use
            warnings.simplefilter("ignore", UserWarning)
            coo = torch.sparse_coo_tensor(torch.stack([rows, cols]), values, shape, check_invariants=False).coalesce()
            self.forward_csr = coo.to_sparse_csr()
            self.backward_csr = coo.t().coalesce().to_sparse_csr()

    def apply(self, x: Tensor) -> Tensor:
        return _SparseProduct.apply(x, self.forward_csr, self.backward_csr)


class _SparseProduct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, w_t: Tensor) -> Tensor:
        ctx.w_t = w_t
        return w @ x

    @staticmethod
    def backward(ctx, grad: Tensor):
        return ctx.w_t @ grad.contiguous(), None, None
