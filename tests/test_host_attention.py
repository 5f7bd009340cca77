"""Each attention grouping equals a direct per-group computation with manual softmax and RoPE."""

from __future__ import annotations

import math

import pytest
import torch

from models.host.aggregator import RopeCache, attend, token_positions
from models.host.layers import Block, RoPE2D

B, F, V, GRID, SPECIALS, C, HEADS = 2, 3, 2, 2, 2, 16, 2
P = SPECIALS + GRID * GRID


def _rope_reference(x: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """Pairwise rotation written out: x [N, hd], pos [N, 2] -> [N, hd]."""
    out = x.clone()
    hd = x.shape[-1]
    D = hd // 2
    for half, coord in ((0, 0), (1, 1)):  # first half of the head turns with y, second with x
        for i in range(D // 2):
            a, b = half * D + i, half * D + i + D // 2
            theta = pos[:, coord].double() * base ** (-2.0 * i / D)
            c, s = torch.cos(theta).to(x.dtype), torch.sin(theta).to(x.dtype)
            out[:, a] = x[:, a] * c - x[:, b] * s
            out[:, b] = x[:, a] * s + x[:, b] * c
    return out


def _block_reference(block: Block, tokens: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """One group: tokens [N, C], pos [N, 2] -> [N, C], attention by explicit softmax."""
    attn = block.attn
    h = block.norm1(tokens)
    qkv = h @ attn.qkv.weight.T + attn.qkv.bias
    q, k, v = qkv.reshape(-1, 3, HEADS, C // HEADS).unbind(1)  # [N, heads, hd]
    heads = []
    for j in range(HEADS):
        qj = _rope_reference(attn.q_norm(q[:, j]), pos, base)
        kj = _rope_reference(attn.k_norm(k[:, j]), pos, base)
        logits = qj @ kj.T / math.sqrt(C // HEADS)
        weights = torch.exp(logits - logits.max(dim=-1, keepdim=True).values)
        weights = weights / weights.sum(dim=-1, keepdim=True)
        heads.append(weights @ v[:, j])
    a = torch.cat(heads, dim=-1) @ attn.proj.weight.T + attn.proj.bias
    x = tokens + block.ls1.gamma * a
    return x + block.ls2.gamma * block.mlp(block.norm2(x))


def _groups(grouping: str) -> list[list[tuple[int, int, int]]]:
    """The (b, f, v) images that attend together, in token order."""
    if grouping == "frame":
        return [[(b, f, v)] for b in range(B) for f in range(F) for v in range(V)]
    if grouping == "spatial":
        return [[(b, f, v) for v in range(V)] for b in range(B) for f in range(F)]
    if grouping == "temporal":
        return [[(b, f, v) for f in range(F)] for b in range(B) for v in range(V)]
    return [[(b, f, v) for f in range(F) for v in range(V)] for b in range(B)]


@pytest.mark.parametrize("grouping", ["frame", "spatial", "temporal", "global"])
def test_grouped_attention_equals_per_group_reference(grouping: str) -> None:
    torch.manual_seed(0)
    block = Block(C, HEADS, mlp_ratio=2.0, qk_norm=True, layerscale_init=0.5).double()
    x = torch.randn(B, F, V, P, C, dtype=torch.float64)
    base = 100.0
    pos = token_positions(GRID, SPECIALS, x.device)
    rope = RopeCache(RoPE2D(base).tables(pos, C // HEADS, x.dtype))
    with torch.no_grad():
        got = attend(block, x, grouping, rope)
        expected = torch.empty_like(x)
        for members in _groups(grouping):
            tokens = torch.cat([x[b, f, v] for b, f, v in members])
            out = _block_reference(block, tokens, pos.repeat(len(members), 1), base)
            for i, (b, f, v) in enumerate(members):
                expected[b, f, v] = out[i * P:(i + 1) * P]
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)


def test_groups_do_not_leak_into_each_other() -> None:
    """Changing one view of frame 0 leaves spatial outputs of other frames untouched."""
    torch.manual_seed(1)
    block = Block(C, HEADS, qk_norm=True, layerscale_init=1.0).double()
    x = torch.randn(B, F, V, P, C, dtype=torch.float64)
    rope = RopeCache(RoPE2D().tables(token_positions(GRID, SPECIALS, x.device), C // HEADS, x.dtype))
    y = x.clone()
    y[:, 0, 1] += torch.randn(P, C, dtype=torch.float64)  # not a constant shift: LayerNorm would remove it
    with torch.no_grad():
        a, b = attend(block, x, "spatial", rope), attend(block, y, "spatial", rope)
        assert torch.equal(a[:, 1:], b[:, 1:]) and not torch.allclose(a[:, 0, 0], b[:, 0, 0])
        a, b = attend(block, x, "temporal", rope), attend(block, y, "temporal", rope)
        assert torch.equal(a[:, :, 0], b[:, :, 0]) and not torch.allclose(a[:, 2, 1], b[:, 2, 1])
