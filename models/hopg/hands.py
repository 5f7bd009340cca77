"""The hand Gaussian field of HOPG ("Volumetric Hand"): 2D Gaussians anchored on posed hand surfaces.

Per hand side present ("left", "right") and frame f:

    pose_f   = pose0_f + hand_pose_f          (axis-angle, MANO layout [16, 3]; delta added)
    transl_f = transl0_f + hand_transl_f      (metres)
    rho'_c   = rho_c + MLP(rho_c, pose_f)     (canonical tets, one pose MLP per side, shared over frames)
    v_p      = LBS(M rho'_c, betas, pose_f, transl_f)

(:class:`models.hand.volumetric.VolumetricHand`). The Gaussians sit at fixed anchors of the
posed surface (:func:`~models.hand.volumetric.anchor_layout`: one per face at its centroid plus
one per vertex by default), so their means and frames are functions of the posed vertices and
follow every deformation; the per-anchor parameters are only the sizes (``log_scales`` [G, 2]),
``opacity_logit`` [G] and the appearance.

Appearance: :class:`~models.hopg.appearance.DecomposedAppearance` (default) evaluates the SH
transfer in each primitive's own frame (``ShadingInputs.rotations`` = the anchor frames on the
posed surface), so shading rotates with every splat under articulation; it does not read
``object_rotation``. The 3DGS baseline (:class:`~models.hopg.appearance.SHColourAppearance`) can
only take one rotation for the whole field: it gets the hand's global orientation (the wrist's
rotation of that frame), so its view-dependent colour turns with the hand as a whole (exact for
the palm, approximate for flexed fingers) instead of staying fixed in the world.

Parameter names follow :mod:`models.hopg.optim`: ``log_scales``, ``opacity_logit`` and the
appearance parameters use the default keys; the hand-specific ones (``hand_pose``,
``hand_transl`` and the pose MLP's ``deformation_mlp``) get their rates from
:func:`hand_learning_rates`, to be merged by the caller::

    build_optimizer({"hands": field, "object": obj}, {**hand_learning_rates(), **overrides})

Splat labels: 1 left hand, 2 right hand (segmentation classes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from models.hand import hand_model
from models.hand.arap import (
    SurfaceCells,
    laplacian_energy,
    surface_arap_cells,
    surface_arap_energy,
    tet_arap_energy,
    tet_mesh_edges,
    volume_kept,
)
from models.hand.lbs import axis_angle_to_matrix
from models.hand.model import HandModel
from models.hand.volumetric import (
    AnchorLayout,
    TetProxy,
    VolumetricHand,
    VolumetricOutput,
    anchor_frames,
    anchor_layout,
    canonical_tet_proxy,
)

from .appearance import Appearance, SHColourAppearance, ShadingInputs, light_albedo, logit, make_appearance
from .fields import Splats, nearest_neighbour_spacing
from .rigid import matrix_to_quat

SIDES = ("left", "right")
#: The ARAP regulariser: "tet" (HOPG's Tet-ARAP of rho'_c) or "surface" (the ablation: surface ARAP of M rho'_c).
ArapKind = Literal["tet", "surface"]
ARAP_KINDS = ("tet", "surface")
HAND_LABELS = {"left": 1, "right": 2}
#: Default initial albedo, linear RGB (a light skin tone).
SKIN_ALBEDO = (0.8, 0.6, 0.5)


def hand_learning_rates() -> dict[str, float]:
    """Adam rates of the hand-specific parameters, to merge into ``build_optimizer``'s rates.

    Adam's step is about lr per coordinate: radians for the pose delta, metres for the
    translation delta. The pose MLP's weights get a small rate: its offsets are metres and sum
    256 hidden units, so each weight's step moves them ~256x the rate.
    """
    return {"hand_pose": 2e-3, "hand_transl": 3e-4, "deformation_mlp": 1e-5}


def shown_triples(shown: np.ndarray | Tensor) -> np.ndarray | Tensor:
    """Which triples of consecutive frames (f, f+1, f+2) all show the hand: [F] bool -> [F - 2]
    bool (numpy or torch). Second differences are taken over these only: an absent hand's
    parameters are not observed."""
    return shown[2:] & shown[1:-1] & shown[:-2]


class HandParameters(NamedTuple):
    """One hand's parameters over F frames: pose [F, 16, 3] axis-angle, transl [F, 3] metres, betas [10]."""

    pose: Tensor | np.ndarray
    transl: Tensor | np.ndarray
    betas: Tensor | np.ndarray


class _VolumetricHand(VolumetricHand):
    """:class:`VolumetricHand` whose pose MLP is registered as ``deformation_mlp`` (the rate key)
    and whose offsets have zero mean over the tet vertices.

    Zero mean: ARAP and the Laplacian of offsets are blind to a rigid shift of the whole
    offset field, so without it the MLP and the pose translation describe the same motion and
    the MLP wanders (started at ground truth, the hand drifted 8 mm in 40 steps at the former
    rate 1e-4; 0.8 mm at 1e-5; the translation part is now removed outright).
    """

    def __init__(self, hand: HandModel, proxy: TetProxy) -> None:
        super().__init__(hand, proxy)
        self.deformation_mlp = self._modules.pop("mlp")

    @property
    def mlp(self):  # VolumetricHand.forward reads self.mlp
        return self._centred_offsets

    def _centred_offsets(self, coords: Tensor, pose: Tensor) -> Tensor:
        offsets = self.deformation_mlp(coords, pose)
        return offsets - offsets.mean(dim=-2, keepdim=True)


class HandSide(nn.Module):
    """The parameters and fixed data of one hand (see :class:`HandField`).

    Parameters: ``hand_pose`` [F, 16, 3] and ``hand_transl`` [F, 3] (deltas on the initial
    values, zeros at init), ``volumetric.deformation_mlp`` (the pose MLP), ``log_scales``
    [G, 2], ``opacity_logit`` [G] and ``appearance``. Buffers: ``initial_pose``,
    ``initial_transl``, the anchor layout and the tet edges; with ``arap="surface"`` also the
    embedded rest surface M rho_c and its ARAP cells, not persistent (they follow from the proxy),
    so the state dict is the same for both kinds.
    """

    def __init__(self, hand: HandModel, proxy: TetProxy, pose: Tensor, transl: Tensor, appearance: str,
                 sh_degree: int | None, albedo: Tensor, scale_factor: float, opacity: float, per_face: int,
                 with_vertices: bool, layout_seed: int, face_stride: int = 1, arap: ArapKind = "tet") -> None:
        super().__init__()
        dt, dev = hand.v_template.dtype, hand.v_template.device
        self.side = hand.side
        self.volumetric = _VolumetricHand(hand, proxy)
        F = pose.shape[0]
        self.register_buffer("initial_pose", pose.to(dt).reshape(F, 16, 3).clone())
        self.register_buffer("initial_transl", transl.to(dt).reshape(F, 3).clone())
        self.hand_pose = nn.Parameter(torch.zeros(F, 16, 3, dtype=dt, device=dev))
        self.hand_transl = nn.Parameter(torch.zeros(F, 3, dtype=dt, device=dev))
        layout = anchor_layout(hand.faces, hand.num_vertices, per_face=per_face, with_vertices=with_vertices,
                               seed=layout_seed)
        if face_stride > 1:  # every face_stride-th face anchor: fewer, larger splats for small images
            keep = torch.arange(0, layout.face_ids.shape[0], face_stride, device=layout.face_ids.device)
            layout = AnchorLayout(layout.face_ids[keep], layout.face_bary[keep], layout.vertex_ids, layout.vertex_ref_ids)
        self.register_buffer("face_ids", layout.face_ids)
        self.register_buffer("face_bary", layout.face_bary.to(dt))
        self.register_buffer("vertex_ids", layout.vertex_ids)
        self.register_buffer("vertex_ref_ids", layout.vertex_ref_ids)
        self.register_buffer("tet_edges", tet_mesh_edges(self.volumetric.tets))
        self.arap = arap
        if arap == "surface":
            # M rho_c rather than the proxy's v_c: zero offsets must cost nothing (the embedding error is ~0.2 mm).
            surface_rest = self.volumetric.embed(self.volumetric.tet_rest)
            cells = surface_arap_cells(surface_rest.double(), hand.faces)  # cotangents of mm-sized faces in f64
            self.register_buffer("surface_rest", surface_rest, persistent=False)
            self.register_buffer("surface_edges", cells.edges, persistent=False)
            self.register_buffer("surface_weights", cells.weights.to(dt), persistent=False)
        g = layout.num_anchors
        rest = torch.as_tensor(proxy.rest_surface, dtype=dt, device=dev)
        rest_means, _ = anchor_frames(rest, hand.faces, layout)
        spacing = nearest_neighbour_spacing(rest_means).clamp_min(1e-5)
        self.log_scales = nn.Parameter(torch.log(scale_factor * spacing)[:, None].expand(g, 2).clone())
        self.opacity_logit = nn.Parameter(torch.full((g,), float(logit(torch.tensor(opacity))), dtype=dt, device=dev))
        colours = albedo.to(dt).to(dev).expand(g, 3).clone()
        self.appearance: Appearance = make_appearance(appearance, colours, sh_degree)

    @property
    def layout(self) -> AnchorLayout:
        return AnchorLayout(self.face_ids, self.face_bary, self.vertex_ids, self.vertex_ref_ids)

    @property
    def faces(self) -> Tensor:
        return self.volumetric.faces

    @property
    def num_gaussians(self) -> int:
        return self.log_scales.shape[0]

    def pose(self, frames: Tensor) -> Tensor:
        """Refined pose [B, 16, 3]."""
        return self.initial_pose[frames] + self.hand_pose[frames]

    def transl(self, frames: Tensor) -> Tensor:
        """Refined translation [B, 3]."""
        return self.initial_transl[frames] + self.hand_transl[frames]

    def forward(self, frames: Tensor) -> VolumetricOutput:
        return self.volumetric(None, self.pose(frames), self.transl(frames))

    def arap_energy(self, out: VolumetricOutput) -> Tensor:
        """Unweighted ARAP of the kind chosen at construction, per frame. [B]"""
        if self.arap == "surface":
            cells = SurfaceCells(self.surface_edges, self.surface_weights)
            return surface_arap_energy(out.canonical_vertices, self.surface_rest, cells)
        return tet_arap_energy(out.tet_vertices, self.volumetric.tet_rest, self.volumetric.tets)


class HandField(nn.Module):
    """Gaussians of one or two hands over F frames, anchored on the volumetric hand (module docstring).

    Args:
        initial: Per side present ("left"/"right"): :class:`HandParameters` (pose [F, 16, 3],
            transl [F, 3], betas [10]; tensors or arrays), e.g. HOST predictions. The shape is
            fixed: the canonical tet proxy is built for these betas.
        appearance: "decomposed" (HOPG) or "baseline" (3DGS SH colour).
        sh_degree: Transfer/light degree for "decomposed", colour degree for "baseline".
        albedo: Initial linear albedo: [3] (every splat) or per side a [3] / [G, 3] tensor.
        scale_factor: Initial tangent sigma as a multiple of the rest anchors' spacing.
        opacity: Initial opacity.
        per_face, with_vertices, layout_seed: The anchor layout (:func:`anchor_layout`).
        face_stride: Keep every n-th face anchor (1: all); the initial sizes follow the spacing.
        arap: The "arap" regulariser: "tet" (HOPG, Tet-ARAP of the tet vertices) or "surface"
            (ablation: surface ARAP of the embedded canonical surface the Gaussians live on).
        cache_dir: Folder for the tet proxies (``canonical_tet_proxy``); None = in-process only.
        proxies: Ready tet proxies per side (skips ``canonical_tet_proxy``); must match the betas.
        hand_models: Hand models per side (default: the built-in hand of ``dtype``/``device``).
        dtype, device: Of the built-in hand models (and so of every parameter).
    """

    def __init__(self, initial: Mapping[str, HandParameters | tuple], appearance: str = "decomposed",
                 sh_degree: int | None = None, albedo: Sequence[float] | Tensor | Mapping[str, Tensor] = SKIN_ALBEDO,
                 scale_factor: float = 0.7, opacity: float = 0.9, per_face: int = 1, with_vertices: bool = True,
                 layout_seed: int = 0, face_stride: int = 1, arap: ArapKind = "tet", cache_dir: str | Path | None = None,
                 proxies: Mapping[str, TetProxy] | None = None, hand_models: Mapping[str, HandModel] | None = None,
                 dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> None:
        super().__init__()
        if arap not in ARAP_KINDS:
            raise ValueError(f"arap must be one of {ARAP_KINDS}, got {arap!r}")
        unknown = set(initial) - set(SIDES)
        if not initial or unknown:
            raise ValueError(f"initial must name sides among {SIDES}, got {sorted(initial)}")
        self.sides = tuple(s for s in SIDES if s in initial)
        hands = {}
        frame_counts = set()
        for side in self.sides:
            pose, transl, betas = (torch.as_tensor(x) for x in HandParameters(*initial[side]))
            hand = (hand_models or {}).get(side)
            if hand is None:
                hand = hand_model(side, device=device, dtype=dtype)
            if hand.side != side:
                raise ValueError(f"hand model for {side!r} is a {hand.side} hand")
            dt, dev = hand.v_template.dtype, hand.v_template.device
            betas = betas.to(dt).reshape(-1)
            proxy = (proxies or {}).get(side)
            if proxy is None:
                proxy = canonical_tet_proxy(hand, betas.cpu(), cache_dir=cache_dir)
            if proxy.side != side or not np.allclose(proxy.betas, betas.cpu().double().numpy(), atol=1e-6):
                raise ValueError(f"{side} tet proxy was built for side {proxy.side!r}, betas {proxy.betas.tolist()}")
            a = albedo[side] if isinstance(albedo, Mapping) else albedo
            a = torch.as_tensor(a, dtype=dt, device=dev)
            frame_counts.add(pose.shape[0])
            hands[side] = HandSide(hand, proxy, pose.to(dev), transl.to(dev), appearance, sh_degree, a,
                                   scale_factor, opacity, per_face, with_vertices, layout_seed, face_stride, arap)
        if len(frame_counts) != 1:
            raise ValueError(f"all hands need the same number of frames, got {sorted(frame_counts)}")
        self.hands = nn.ModuleDict(hands)

    # ---- sizes -----------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return self.hands[self.sides[0]].initial_pose.shape[0]

    @property
    def num_gaussians(self) -> int:
        """All splats of one frame (both hands)."""
        return sum(h.num_gaussians for h in self.hands.values())

    def faces(self, side: str) -> Tensor:
        """Triangles of one hand's surface. [F, 3] int64"""
        return self.hands[side].faces

    def _frames(self, frames: Sequence[int] | Tensor | int | None) -> Tensor:
        dev = self.hands[self.sides[0]].hand_pose.device
        if frames is None:
            return torch.arange(self.num_frames, device=dev)
        return torch.as_tensor(frames, dtype=torch.int64, device=dev).reshape(-1)

    # ---- geometry --------------------------------------------------------------------------
    def posed(self, frames: Sequence[int] | Tensor | int | None = None) -> dict[str, VolumetricOutput]:
        """Volumetric hand outputs per side for B frames (batched; all frames if None)."""
        f = self._frames(frames)
        return {side: self.hands[side](f) for side in self.sides}

    def vertices(self, frames: Sequence[int] | Tensor | int | None = None) -> dict[str, Tensor]:
        """Posed surface per side. [B, V, 3]"""
        return {side: out.vertices for side, out in self.posed(frames).items()}

    def scales(self, side: str) -> Tensor:
        """Tangent standard deviations of one hand's splats, metres. [G, 2]"""
        return torch.exp(self.hands[side].log_scales)

    def opacities(self, side: str) -> Tensor:
        """Opacities in (0, 1). [G]"""
        return torch.sigmoid(self.hands[side].opacity_logit)

    def _geometry(self, frame: int, posed: Mapping[str, VolumetricOutput] | None,
                  sides: Sequence[str] | None = None):
        """Per side (default all): (means [G, 3], frames [G, 3, 3], quats [G, 4]) of one frame."""
        sides = self.sides if sides is None else tuple(s for s in self.sides if s in sides)
        if posed is None:
            f = self._frames([frame])
            posed = {side: self.hands[side](f) for side in sides}
        out = {}
        for side in sides:
            h = self.hands[side]
            verts = posed[side].vertices[0]
            means, rot = anchor_frames(verts, h.faces, h.layout)
            out[side] = means, rot, matrix_to_quat(rot)
        return out

    def _labels(self, side: str, device: torch.device) -> Tensor:
        return torch.full((self.hands[side].num_gaussians,), HAND_LABELS[side], dtype=torch.int64, device=device)

    def splats(self, frame: int, camera_centres: Tensor,
               posed: Mapping[str, VolumetricOutput] | None = None, sides: Sequence[str] | None = None) -> Splats:
        """World-frame splats of the hands (labels 1 left, 2 right) with per-view colours [V, N, 3].

        ``posed`` may pass ``self.posed([frame])`` when the caller needs it anyway (regularisers);
        ``sides`` limits the splats to the hands present in the frame (default: all).
        """
        parts = []
        for side, (means, rot, quats) in self._geometry(frame, posed, sides).items():
            h = self.hands[side]
            if isinstance(h.appearance, SHColourAppearance):
                root = axis_angle_to_matrix(h.pose(self._frames([frame]))[0, 0])
            else:  # DecomposedAppearance reads only the per-primitive rotations
                root = torch.eye(3, dtype=means.dtype, device=means.device)
            colours = h.appearance(ShadingInputs(means, rot, root, camera_centres.to(means.dtype)))
            parts.append(Splats(means, quats, self.scales(side), self.opacities(side), colours,
                                self._labels(side, means.device), light_albedo(h.appearance)))
        return Splats.cat(parts)

    def reflectance_splats(self, frame: int, n_views: int, posed: Mapping[str, VolumetricOutput] | None = None,
                           sides: Sequence[str] | None = None) -> Splats:
        """Splats coloured by the view-independent reflectance (albedo), for albedo renders."""
        parts = []
        for side, (means, _, quats) in self._geometry(frame, posed, sides).items():
            h = self.hands[side]
            colours = h.appearance.reflectance()[None].expand(n_views, -1, -1)
            parts.append(Splats(means, quats, self.scales(side), self.opacities(side), colours,
                                self._labels(side, means.device)))
        return Splats.cat(parts)

    # ---- regularisers ----------------------------------------------------------------------
    def regularisers(self, frames: Sequence[int] | Tensor | int | None = None,
                     posed: Mapping[str, VolumetricOutput] | None = None) -> dict[str, Tensor]:
        """Unweighted "arap" (Tet-ARAP of rho'_c vs rho_c, or surface ARAP of M rho'_c vs M rho_c with
        ``arap="surface"``) and "laplacian" (of the MLP offsets, m^2), each the mean over frames and
        sides. Scalars; the caller applies ARAP_WEIGHT / LAPLACIAN_WEIGHT."""
        if posed is None:
            posed = self.posed(frames)
        arap, lap = [], []
        for side in self.sides:
            h, out = self.hands[side], posed[side]
            arap.append(h.arap_energy(out).mean())
            lap.append(laplacian_energy(out.offsets, h.tet_edges).mean())
        return {"arap": torch.stack(arap).mean(), "laplacian": torch.stack(lap).mean()}

    def volume_kept(self, frames: Sequence[int] | Tensor | int | None = None,
                    posed: Mapping[str, VolumetricOutput] | None = None) -> dict[str, Tensor]:
        """Per side, the canonical volume kept per frame: deformed tet volume (rho'_c, before LBS)
        over the rest tet volume (rho_c). [B]; 1 = volume preserved (the ARAP ablation's measure)."""
        if posed is None:
            posed = self.posed(frames)
        return {side: volume_kept(posed[side].tet_vertices, self.hands[side].volumetric.tet_rest,
                                  self.hands[side].volumetric.tets) for side in self.sides}

    def temporal_smoothness(self, frames: Sequence[int] | Tensor | None = None,
                            posed: Mapping[str, VolumetricOutput] | None = None,
                            present: Mapping[str, Sequence[bool] | np.ndarray] | None = None) -> Tensor:
        """Mean squared second difference (m^2) of the 21 keypoints (16 joints + 5 fingertip vertices)
        over the batch's frames, which should be consecutive and ascending; mean over sides.
        Zero under constant velocity and for fewer than three frames.

        ``present`` ({side: [B] bool}, the batch's frames; default: all present) limits each side's
        term to the triples of frames that all show the hand. Why: an absent hand's parameters
        are not observed, and where it enters or leaves the view the true motion is not smooth
        either; over those triples the term pulled the cpu-profile job's first and last frames of
        a hand from 7 mm to 17-19 mm off (RESULTS.md, 2026-12-20 04:10)."""
        if posed is None:
            posed = self.posed(frames)
        terms = []
        for side in self.sides:
            out = posed[side]
            tips = out.vertices[:, self.hands[side].volumetric.hand.tip_ids]
            k = torch.cat([out.joints, tips], dim=1)  # [B, 21, 3]
            acc = k[2:] - 2 * k[1:-1] + k[:-2]
            per_triple = (acc * acc).sum(-1).mean(-1)  # [max(B - 2, 0)]
            if present is not None and side in present:
                shown = torch.as_tensor(np.asarray(present[side], bool), device=k.device)
                if shown.shape[0] != k.shape[0]:
                    raise ValueError(f"{side} hand: presence covers {shown.shape[0]} frames, the batch {k.shape[0]}")
                per_triple = per_triple[shown_triples(shown)]
            terms.append(per_triple.mean() if per_triple.numel() else k.sum() * 0.0)
        return torch.stack(terms).mean()

    # ---- export ----------------------------------------------------------------------------
    @torch.no_grad()
    def parameters_per_frame(self) -> dict[str, HandParameters]:
        """Refined parameters per side as float64 numpy: pose [F, 16, 3], transl [F, 3], betas [10]."""
        f = self._frames(None)
        out = {}
        for side in self.sides:
            h = self.hands[side]
            out[side] = HandParameters(h.pose(f).detach().cpu().double().numpy(),
                                       h.transl(f).detach().cpu().double().numpy(),
                                       h.volumetric.betas.detach().cpu().double().numpy())
        return out


__all__ = ["HandField", "HandSide", "HandParameters", "hand_learning_rates", "HAND_LABELS", "SKIN_ALBEDO", "SIDES",
           "ARAP_KINDS", "ArapKind", "shown_triples"]
