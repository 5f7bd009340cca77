"""Integrated Directional Encoding (Ref-NeRF, Verbin et al. 2022).

The IDE of a direction r with roughness rho is the expectation of the SH basis under a
von Mises-Fisher lobe around r with concentration kappa = 1 / rho; Ref-NeRF's closed form
is ``E[Y_l^m] = A_l(kappa) Y_l^m(r)`` with ``A_l(kappa) ~= exp(-l(l+1) / (2 kappa))``.
We use real SH of the bands 2^0 .. 2^(levels-1) (Ref-NeRF's l in {1, 2, 4, 8, 16}).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .sh import sh_band_basis


def ide_bands(levels: int) -> list[int]:
    """SH bands the IDE uses: 1, 2, 4, ... (``levels`` of them)."""
    return [2 ** i for i in range(levels)]


def ide_dim(levels: int) -> int:
    """Width of the IDE feature: sum of 2l + 1 over its bands."""
    return sum(2 * l + 1 for l in ide_bands(levels))


def ide_attenuation(l: int | Tensor, roughness: Tensor) -> Tensor:
    """A_l = exp(-l(l+1)/2 * rho) per roughness value rho (= 1/kappa). [...]"""
    return torch.exp(-0.5 * l * (l + 1) * roughness)


def integrated_directional_encoding(directions: Tensor, roughness: Tensor, levels: int = 3) -> Tensor:
    """IDE features of unit directions.

    Args:
        directions: Unit reflection directions. [..., 3]
        roughness: rho >= 0 (1 / vMF concentration), broadcastable to directions' batch. [...]
        levels: Number of bands (l = 1, 2, 4, ...).

    Returns:
        Attenuated real SH features, band by band. [..., ide_dim(levels)]
    """
    bands = ide_bands(levels)
    basis = sh_band_basis(directions, tuple(bands))
    degree = torch.tensor([l for l in bands for _ in range(2 * l + 1)], dtype=basis.dtype, device=basis.device)
    return ide_attenuation(degree, roughness[..., None]) * basis  # every band at once
