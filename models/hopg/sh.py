"""Real spherical harmonics: basis of any degree and rotation of SH coefficients per band.

Convention (graphics, no Condon-Shortley phase), coefficients ordered band by band and
m = -l..l inside a band; for l <= 2 this is the familiar
``[Y00, y, z, x, xy, yz, 3z^2-1, xz, x^2-y^2]`` (matches ``tasks/synth/render.sh_basis``).

Rotation: a band-l function with coefficients c rotated by R, ``g(v) = f(R^T v)``, has
coefficients ``D_l(R) c``. ``D_l`` is found by least squares on fixed sample directions:
band l is closed under rotation, so the projection is exact to numerical precision.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor


def num_coeffs(degree: int) -> int:
    """Number of real SH coefficients up to ``degree``: (degree + 1)^2."""
    return (degree + 1) ** 2


def band_slice(l: int) -> slice:
    """Slice of band ``l`` inside a coefficient vector."""
    return slice(l * l, (l + 1) * (l + 1))


def _normalisation(l: int, m: int) -> float:
    return math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))


def sh_basis(directions: Tensor, degree: int) -> Tensor:
    """Real SH basis at unit directions.

    Args:
        directions: Unit vectors. [..., 3]
        degree: Highest band n (>= 0).

    Returns:
        Basis values, band by band, m = -l..l. [..., (n + 1)^2]
    """
    if degree < 0:
        raise ValueError(f"degree must be >= 0, got {degree}")
    x, y, z = directions.unbind(-1)
    # Re/Im of (x + iy)^m: cos(m phi) sin^m(theta), sin(m phi) sin^m(theta).
    cos_m = [torch.ones_like(x)]
    sin_m = [torch.zeros_like(x)]
    for _ in range(degree):
        c, s = cos_m[-1], sin_m[-1]
        cos_m.append(c * x - s * y)
        sin_m.append(c * y + s * x)
    # Associated Legendre P_l^m(z) / sin^m(theta), a polynomial in z (no CS phase).
    legendre: dict[tuple[int, int], Tensor] = {}
    for m in range(degree + 1):
        pmm = torch.full_like(z, float(math.prod(range(1, 2 * m, 2))) if m > 0 else 1.0)
        legendre[(m, m)] = pmm
        if m + 1 <= degree:
            legendre[(m + 1, m)] = (2 * m + 1) * z * pmm
        for l in range(m + 2, degree + 1):
            legendre[(l, m)] = ((2 * l - 1) * z * legendre[(l - 1, m)]
                                - (l + m - 1) * legendre[(l - 2, m)]) / (l - m)
    out = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            k = _normalisation(l, abs(m))
            if m == 0:
                out.append(k * legendre[(l, 0)])
            elif m > 0:
                out.append(math.sqrt(2.0) * k * legendre[(l, m)] * cos_m[m])
            else:
                out.append(math.sqrt(2.0) * k * legendre[(l, -m)] * sin_m[-m])
    return torch.stack(out, dim=-1)


def sh_eval(coeffs: Tensor, directions: Tensor) -> Tensor:
    """Evaluate SH functions at directions.

    Args:
        coeffs: Coefficients. [..., (n + 1)^2, C]
        directions: Unit vectors, broadcastable to coeffs' batch. [..., 3]

    Returns:
        Values. [..., C]
    """
    degree = int(round(math.sqrt(coeffs.shape[-2]))) - 1
    return torch.einsum("...k,...kc->...c", sh_basis(directions, degree), coeffs)


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float64, device: torch.device | None = None) -> Tensor:
    """n nearly uniform unit directions (golden-angle spiral). [n, 3]"""
    i = torch.arange(n, dtype=dtype, device=device) + 0.5
    z = 1.0 - 2.0 * i / n
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


@lru_cache(maxsize=16)
def _band_samples(l: int) -> tuple[Tensor, Tensor]:
    """Sample directions for band l and the pseudo-inverse of that band's basis there."""
    dirs = fibonacci_sphere(max(4 * (2 * l + 1), 16))
    basis = sh_basis(dirs, l)[:, band_slice(l)]
    return dirs, torch.linalg.pinv(basis)


def sh_rotation_matrices(rotations: Tensor, degree: int) -> list[Tensor]:
    """Per-band SH rotation matrices D_l(R), differentiable w.r.t. R.

    Args:
        rotations: Rotation matrices. [..., 3, 3]
        degree: Highest band n.

    Returns:
        n + 1 tensors; entry l is [..., 2l+1, 2l+1] with
        ``Y_l(R^T v) = D_l(R)^T Y_l(v)``, i.e. coefficients rotate as ``c' = D_l c``.
    """
    mats = []
    for l in range(degree + 1):
        if l == 0:
            mats.append(torch.ones(*rotations.shape[:-2], 1, 1, dtype=rotations.dtype, device=rotations.device))
            continue
        dirs, pinv = _band_samples(l)
        dirs = dirs.to(rotations)
        pinv = pinv.to(rotations)
        # R^T v for every sample direction v: rows v^T R.
        rotated = torch.einsum("sj,...jk->...sk", dirs, rotations)
        # Y(R^T v) = D^T Y(v) for every sample: rows give basis_rot = Y(V) D, so D = pinv Y(R^T V).
        basis_rot = sh_basis(rotated, l)[..., band_slice(l)]  # [..., S, 2l+1]
        mats.append(torch.einsum("ks,...sj->...kj", pinv, basis_rot))
    return mats


def rotate_sh(coeffs: Tensor, rotations: Tensor) -> Tensor:
    """Rotate SH coefficients: the result evaluated at v equals the input at R^T v.

    Args:
        coeffs: Coefficients. [..., (n + 1)^2, C]
        rotations: Rotations, broadcastable to coeffs' batch. [..., 3, 3]

    Returns:
        Rotated coefficients. [..., (n + 1)^2, C]
    """
    degree = int(round(math.sqrt(coeffs.shape[-2]))) - 1
    out = []
    for l, d in enumerate(sh_rotation_matrices(rotations, degree)):
        out.append(torch.einsum("...ij,...jc->...ic", d, coeffs[..., band_slice(l), :]))
    return torch.cat(out, dim=-2)


#: Clamped-cosine convolution factors A_l / pi per band (Ramamoorthi & Hanrahan), l = 0..4.
_COSINE_LOBE = [1.0, 2.0 / 3.0, 0.25, 0.0, -1.0 / 24.0]


def cosine_lobe_coeffs(degree: int, dtype: torch.dtype = torch.float32,
                       device: torch.device | None = None) -> Tensor:
    """SH transfer of a surface with normal +z: ``max(0, cos)/pi`` projected per band.

    Evaluating ``sum_i L_i d_i`` with these coefficients gives irradiance / pi for a
    radiance environment L. [(n + 1)^2]
    """
    pole = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    basis = sh_basis(pole, degree)
    factor = torch.tensor([_COSINE_LOBE[l] if l < len(_COSINE_LOBE) else 0.0
                           for l in range(degree + 1) for _ in range(2 * l + 1)], dtype=torch.float64)
    return (basis * factor).to(dtype=dtype, device=device)
