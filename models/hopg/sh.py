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

from .rigid import quat_to_matrix


def num_coeffs(degree: int) -> int:
    """Number of real SH coefficients up to ``degree``: (degree + 1)^2."""
    return (degree + 1) ** 2


def band_slice(l: int) -> slice:
    """Slice of band ``l`` inside a coefficient vector."""
    return slice(l * l, (l + 1) * (l + 1))


def _normalisation(l: int, m: int) -> float:
    return math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))


Polynomial = dict[tuple[int, int, int], float]
"""A polynomial in (x, y, z): exponents (a, b, c) -> coefficient."""


def _poly_add(p: Polynomial, q: Polynomial, qk: float = 1.0) -> Polynomial:
    out = dict(p)
    for e, c in q.items():
        out[e] = out.get(e, 0.0) + qk * c
    return out


def _poly_mul(p: Polynomial, q: Polynomial) -> Polynomial:
    out: Polynomial = {}
    for (a, b, c), u in p.items():
        for (d, e, f), v in q.items():
            key = (a + d, b + e, c + f)
            out[key] = out.get(key, 0.0) + u * v
    return out


def _scale(p: Polynomial, k: float) -> Polynomial:
    return {e: k * c for e, c in p.items()}


@lru_cache(maxsize=32)
def sh_polynomials(degree: int) -> tuple[Polynomial, ...]:
    """The real SH basis functions up to ``degree`` as polynomials in (x, y, z), band by band,
    m = -l..l: the definition of the basis, found once by running its recurrences on polynomials.

    With ``cos_m + i sin_m = (x + iy)^m`` (cos(m phi) sin^m(theta)) and the associated Legendre
    functions divided by sin^m(theta), ``P_l^m(z) / sin^m`` (polynomials in z, no Condon-Shortley
    phase): ``Y_l^0 = k_l0 P_l^0``, ``Y_l^m = sqrt(2) k_lm P_l^|m| cos_m`` (m > 0) or ``sin_|m|``
    (m < 0), ``k_lm`` the usual normalisation."""
    if degree < 0:
        raise ValueError(f"degree must be >= 0, got {degree}")
    one: Polynomial = {(0, 0, 0): 1.0}
    x, y, z = {(1, 0, 0): 1.0}, {(0, 1, 0): 1.0}, {(0, 0, 1): 1.0}
    cos_m, sin_m = [one], [{}]
    for _ in range(degree):
        c, s = cos_m[-1], sin_m[-1]
        cos_m.append(_poly_add(_poly_mul(c, x), _poly_mul(s, y), -1.0))
        sin_m.append(_poly_add(_poly_mul(c, y), _poly_mul(s, x)))
    legendre: dict[tuple[int, int], Polynomial] = {}
    for m in range(degree + 1):
        pmm = _scale(one, float(math.prod(range(1, 2 * m, 2))) if m > 0 else 1.0)
        legendre[(m, m)] = pmm
        if m + 1 <= degree:
            legendre[(m + 1, m)] = _scale(_poly_mul(z, pmm), 2 * m + 1)
        for l in range(m + 2, degree + 1):
            legendre[(l, m)] = _scale(_poly_add(_scale(_poly_mul(z, legendre[(l - 1, m)]), 2 * l - 1),
                                                legendre[(l - 2, m)], -(l + m - 1)), 1.0 / (l - m))
    out = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            k = _normalisation(l, abs(m))
            if m == 0:
                out.append(_scale(legendre[(l, 0)], k))
            else:
                out.append(_scale(_poly_mul(legendre[(l, abs(m))], cos_m[m] if m > 0 else sin_m[-m]), math.sqrt(2.0) * k))
    return tuple({e: c for e, c in p.items() if c != 0.0} for p in out)


@lru_cache(maxsize=64)
def _monomial_table(bands: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """The exponents (a, b, c) of the monomials x^a y^b z^c that the basis of ``bands`` uses,
    [3, M] int64, and the basis's coefficients on them, [M, K] float64."""
    polys = sh_polynomials(max(bands))
    rows = [polys[i] for l in bands for i in range(l * l, (l + 1) * (l + 1))]
    monomials = sorted({e for p in rows for e in p})
    column = {e: j for j, e in enumerate(monomials)}
    coeffs = torch.zeros(len(monomials), len(rows), dtype=torch.float64)
    for k, p in enumerate(rows):
        for e, v in p.items():
            coeffs[column[e], k] = v
    return torch.tensor(monomials, dtype=torch.int64).T.contiguous(), coeffs


def sh_band_basis(directions: Tensor, bands: tuple[int, ...]) -> Tensor:
    """Real SH basis of the listed bands at unit directions, band after band, m = -l..l.

    The monomials x^a y^b z^c the bands use times their coefficients from
    :func:`sh_polynomials`, computed coordinate-major (rows of all directions, so every
    elementwise product runs over one long contiguous row): a handful of tensor operations
    whatever the degree, where the recurrences took hundreds on [..., 1]-wide slices (the basis
    was the largest share of a HOPG step's operations).

    Args:
        directions: Unit vectors. [..., 3]
        bands: Bands l to return (e.g. ``(1, 2, 4)`` for the IDE).

    Returns:
        Basis values. [..., sum of 2l + 1]
    """
    exponents, coeffs = _monomial_table(tuple(bands))
    rows = directions.reshape(-1, 3).T.contiguous()  # [3, M]
    powers = [torch.ones_like(rows)]
    for _ in range(int(exponents.max())):
        powers.append(powers[-1] * rows)
    table = torch.stack(powers, dim=1)  # [3, top + 1, M]: x^k, y^k, z^k
    a, b, c = exponents.to(directions.device)
    monomials = table[0, a] * table[1, b] * table[2, c]  # [monomials, M]
    return (coeffs.T.to(monomials) @ monomials).T.reshape(*directions.shape[:-1], coeffs.shape[1])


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
    return sh_band_basis(directions, tuple(range(degree + 1)))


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
    basis = sh_band_basis(dirs, (l,))
    return dirs, torch.linalg.pinv(basis)


def _band_rotation_by_samples(rotations: Tensor, l: int) -> Tensor:
    """D_l(R) by least squares on fixed sample directions: ``Y(R^T v) = D^T Y(v)`` for every sample
    v, so ``D = pinv(Y(V)) Y(R^T V)``. [..., 2l+1, 2l+1]"""
    dirs, pinv = _band_samples(l)
    rotated = torch.einsum("sj,...jk->...sk", dirs.to(rotations), rotations)  # rows v^T R = (R^T v)^T
    return torch.einsum("ks,...sj->...kj", pinv.to(rotations), sh_band_basis(rotated, (l,)))


#: Bands whose rotation is evaluated as a polynomial in R's entries (9^l features per matrix).
_POLYNOMIAL_BANDS = 2


@lru_cache(maxsize=8)
def _band_rotation_polynomial(l: int) -> Tensor:
    """D_l(R) on rotations is a homogeneous polynomial of degree l in R's entries (Y_l is one of
    degree l on the unit sphere, R^T v linear in R): its coefficients on the l-fold outer product
    of R's entries, [9^l, (2l+1)^2] float64, fitted exactly to :func:`_band_rotation_by_samples`
    on random rotations."""
    g = torch.Generator().manual_seed(l)
    q = torch.nn.functional.normalize(torch.randn(8 * 9 ** l, 4, generator=g, dtype=torch.float64), dim=-1)
    R = quat_to_matrix(q)
    features = _outer_power(R, l)
    target = _band_rotation_by_samples(R, l).flatten(-2)
    coeffs = torch.linalg.lstsq(features, target, driver="gelsd").solution
    residual = float((features @ coeffs - target).abs().max())
    if residual > 1e-9:  # the polynomial is exact: anything else is a bug here
        raise ArithmeticError(f"SH band {l}: rotation polynomial residual {residual:.2e}")
    return coeffs


def _outer_power(rotations: Tensor, l: int) -> Tensor:
    """The l-fold outer product of each matrix's 9 entries, flattened. [..., 9^l]"""
    flat = rotations.flatten(-2)
    out = flat
    for _ in range(l - 1):
        out = (out[..., :, None] * flat[..., None, :]).flatten(-2)
    return out


def sh_rotation_matrices(rotations: Tensor, degree: int) -> list[Tensor]:
    """Per-band SH rotation matrices D_l(R), differentiable w.r.t. R.

    Bands up to 2 (the transfer's default degree) as polynomials in R (one product per band);
    higher bands by least squares on sample directions.

    Args:
        rotations: Rotation matrices. [..., 3, 3]
        degree: Highest band n.

    Returns:
        n + 1 tensors; entry l is [..., 2l+1, 2l+1] with
        ``Y_l(R^T v) = D_l(R)^T Y_l(v)``, i.e. coefficients rotate as ``c' = D_l c``.
    """
    mats = [torch.ones(*rotations.shape[:-2], 1, 1, dtype=rotations.dtype, device=rotations.device)]
    for l in range(1, degree + 1):
        if l <= _POLYNOMIAL_BANDS:
            d = _outer_power(rotations, l) @ _band_rotation_polynomial(l).to(rotations)
            mats.append(d.reshape(*rotations.shape[:-2], 2 * l + 1, 2 * l + 1))
        else:
            mats.append(_band_rotation_by_samples(rotations, l))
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
