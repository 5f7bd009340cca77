"""Per-Gaussian appearance: HOPG's decomposed model and the 3DGS SH-colour baseline.

Both produce *linear* RGB per view, [V, N, 3]; the fitting code blends them with the
renderer and applies the display gamma afterwards.

Decomposed (paper Sec. 3.2, after Saito et al. 2024 and Ref-NeRF):
    C_diff = a * sum_i L_i d_i(R)             d: SH transfer in the primitive's frame
    C      = C_diff + s * MLP_spec(IDE(r, rho))   r: view direction reflected about n
Baseline (3DGS): C = sum_i c_i Y_i(v), v the view direction in the object's frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .ide import ide_dim, integrated_directional_encoding
from .sh import cosine_lobe_coeffs, num_coeffs, rotate_sh, sh_basis


@dataclass
class ShadingInputs:
    """Geometry an appearance model needs for one frame.

    Attributes:
        means: Splat centres, world frame. [N, 3]
        rotations: Primitive-to-world rotations (columns: tangents, normal). [N, 3, 3]
        object_rotation: Canonical-to-world rotation of the whole field. [3, 3]
        camera_centres: Camera centres, world frame. [V, 3]
    """

    means: Tensor
    rotations: Tensor
    object_rotation: Tensor
    camera_centres: Tensor


def logit(p: Tensor, eps: float = 1e-4) -> Tensor:
    """Inverse sigmoid, clamped away from 0 and 1."""
    p = p.clamp(eps, 1 - eps)
    return torch.log(p) - torch.log1p(-p)


def view_directions(means: Tensor, camera_centres: Tensor) -> Tensor:
    """Unit directions from each splat towards each camera. [V, N, 3]"""
    d = camera_centres[:, None, :] - means[None]
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def reflect(view_dirs: Tensor, normals: Tensor) -> Tensor:
    """Reflect directions-to-camera about normals flipped to face the camera.

    Args:
        view_dirs: Unit directions splat -> camera. [V, N, 3]
        normals: Unit splat normals, world frame. [N, 3]

    Returns:
        Reflected directions ``2 (n.w) n - w``. [V, N, 3]
    """
    cos = (view_dirs * normals[None]).sum(-1, keepdim=True)
    n = torch.where(cos < 0, -normals[None], normals[None])
    return 2 * cos.abs() * n - view_dirs


class SpecularMLP(nn.Module):
    """Small MLP from IDE features (+ n.w) to a non-negative RGB specular residual."""

    def __init__(self, in_dim: int, hidden: int = 32, layers: int = 2) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        d = in_dim
        for _ in range(layers):
            mods += [nn.Linear(d, hidden), nn.ReLU()]
            d = hidden
        mods.append(nn.Linear(d, 3))
        self.net = nn.Sequential(*mods)

    def forward(self, features: Tensor) -> Tensor:
        """features [..., in_dim] -> [..., 3] >= 0."""
        return nn.functional.softplus(self.net(features) - 1.0)


class DecomposedAppearance(nn.Module):
    """Albedo x SH-transfer diffuse under a learnable SH environment + IDE specular.

    Args:
        albedo: Initial linear albedo in (0, 1). [N, 3]
        sh_degree: Degree n of transfer and light (default 2).
        ide_levels: IDE bands 1, 2, 4, ... (default 3 -> l in {1, 2, 4}).
        roughness: Initial roughness rho.
        specular: Initial specular intensity s.
        environment: Optional initial environment radiance SH. [(n+1)^2, 3]
    """

    kind = "decomposed"

    def __init__(self, albedo: Tensor, sh_degree: int = 2, ide_levels: int = 3, roughness: float = 0.3,
                 specular: float = 0.1, environment: Tensor | None = None, hidden: int = 32) -> None:
        super().__init__()
        n = albedo.shape[0]
        k = num_coeffs(sh_degree)
        dt, dev = albedo.dtype, albedo.device
        self.sh_degree, self.ide_levels = sh_degree, ide_levels
        self.albedo_logit = nn.Parameter(logit(albedo))
        # A surfel facing +z in its own frame: the clamped-cosine transfer.
        self.transfer = nn.Parameter(cosine_lobe_coeffs(sh_degree, dt, dev).expand(n, k).clone())
        self.roughness_logit = nn.Parameter(torch.full((n,), float(logit(torch.tensor(roughness))), dtype=dt, device=dev))
        self.specular_logit = nn.Parameter(torch.full((n,), float(logit(torch.tensor(specular))), dtype=dt, device=dev))
        if environment is None:
            environment = torch.zeros(k, 3, dtype=dt, device=dev)
            environment[0] = math.sqrt(4 * math.pi)  # constant unit radiance
        self.environment = nn.Parameter(environment.to(dt).clone())
        self.specular_mlp = SpecularMLP(ide_dim(ide_levels) + 1, hidden).to(dt).to(dev)

    @property
    def num_gaussians(self) -> int:
        return self.albedo_logit.shape[0]

    def albedo(self) -> Tensor:
        """Linear albedo a. [N, 3]"""
        return torch.sigmoid(self.albedo_logit)

    def roughness(self) -> Tensor:
        """rho in (0, 1). [N]"""
        return torch.sigmoid(self.roughness_logit)

    def specular(self) -> Tensor:
        """s in (0, 1). [N]"""
        return torch.sigmoid(self.specular_logit)

    def world_transfer(self, rotations: Tensor) -> Tensor:
        """Transfer coefficients rotated into the world: d(R). [N, (n+1)^2]"""
        return rotate_sh(self.transfer[..., None], rotations)[..., 0]

    def diffuse(self, rotations: Tensor) -> Tensor:
        """C_diff = a * sum_i L_i d_i(R). [N, 3]"""
        shading = self.world_transfer(rotations) @ self.environment
        return self.albedo() * shading

    def specular_colour(self, inputs: ShadingInputs) -> Tensor:
        """s * MLP_spec(IDE(r, rho)) per view. [V, N, 3]"""
        normals = inputs.rotations[..., :, 2]
        w = view_directions(inputs.means, inputs.camera_centres)
        r = reflect(w, normals)
        ide = integrated_directional_encoding(r, self.roughness()[None].expand(r.shape[:-1]), self.ide_levels)
        cos = (w * normals[None]).sum(-1, keepdim=True).abs()
        return self.specular()[None, :, None] * self.specular_mlp(torch.cat([ide, cos], dim=-1))

    def forward(self, inputs: ShadingInputs) -> Tensor:
        """Total linear colour per view. [V, N, 3]"""
        return self.diffuse(inputs.rotations)[None] + self.specular_colour(inputs)

    def reflectance(self) -> Tensor:
        """The view-independent colour this model calls intrinsic: the albedo. [N, 3]"""
        return self.albedo()

    def select(self, rows: Tensor) -> None:
        """Keep the Gaussians ``rows`` picks: a bool mask [N] or indices (repeats copy a Gaussian)."""
        for name in ("albedo_logit", "transfer", "roughness_logit", "specular_logit"):
            setattr(self, name, nn.Parameter(getattr(self, name).detach()[rows].clone()))


class SHColourAppearance(nn.Module):
    """3DGS baseline: view-dependent SH colour per Gaussian, in the object's frame.

    Args:
        colour: Initial linear colour. [N, 3]
        sh_degree: SH degree (3DGS uses 3).
    """

    kind = "baseline"

    def __init__(self, colour: Tensor, sh_degree: int = 3) -> None:
        super().__init__()
        n = colour.shape[0]
        self.sh_degree = sh_degree
        coeffs = torch.zeros(n, num_coeffs(sh_degree), 3, dtype=colour.dtype, device=colour.device)
        coeffs[:, 0] = colour / sh_basis(torch.tensor([0.0, 0.0, 1.0]), 0)[0].item()
        self.sh = nn.Parameter(coeffs)

    @property
    def num_gaussians(self) -> int:
        return self.sh.shape[0]

    def forward(self, inputs: ShadingInputs) -> Tensor:
        """Linear colour per view, >= 0. [V, N, 3]"""
        w = -view_directions(inputs.means, inputs.camera_centres)  # camera -> splat, as in 3DGS
        local = w @ inputs.object_rotation  # R^T w, rows
        return torch.einsum("vnk,nkc->vnc", sh_basis(local, self.sh_degree), self.sh).clamp_min(0.0)

    def reflectance(self) -> Tensor:
        """View-averaged colour (the DC term), the baseline's stand-in for albedo. [N, 3]"""
        return (self.sh[:, 0] * sh_basis(torch.tensor([0.0, 0.0, 1.0]), 0)[0].item()).clamp_min(0.0)

    def select(self, rows: Tensor) -> None:
        """Keep the Gaussians ``rows`` picks: a bool mask [N] or indices (repeats copy a Gaussian)."""
        self.sh = nn.Parameter(self.sh.detach()[rows].clone())


Appearance = DecomposedAppearance | SHColourAppearance


def light_albedo(appearance: Appearance) -> Tensor | None:
    """The albedo a key light multiplies: the decomposed model's; None for the baseline, whose SH
    colour already holds all the light it saw."""
    return appearance.albedo() if isinstance(appearance, DecomposedAppearance) else None


def make_appearance(kind: str, colours: Tensor, sh_degree: int | None = None) -> Appearance:
    """The appearance model by name: "decomposed" (HOPG; transfer/light degree, default 2) or
    "baseline" (3DGS SH colour; colour degree, default 3), initialised from linear colours [N, 3]."""
    if kind == "decomposed":
        return DecomposedAppearance(colours, sh_degree=sh_degree or 2)
    if kind == "baseline":
        return SHColourAppearance(colours, sh_degree=3 if sh_degree is None else sh_degree)
    raise ValueError(f"appearance must be 'decomposed' or 'baseline', got {kind!r}")
