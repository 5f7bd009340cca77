"""Rendering one frame of the HOPG scene: object field, optional hand field, background."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from .fields import BackgroundField, ObjectField, Splats
from .hands import HandField
from .render import Backend, RenderOutput, render, resolve_backend
from .sun import SunLight

#: Display transfer: the captures store sRGB-like gamma-encoded colour (linear^(1/2.2)).
DISPLAY_GAMMA = 2.2


def camera_centres(world_to_cam: Tensor) -> Tensor:
    """Camera centres in the world, -R^T t. [V, 3] (world_to_cam [V, 4, 4])"""
    R, t = world_to_cam[:, :3, :3], world_to_cam[:, :3, 3]
    return -(R.transpose(-1, -2) @ t[..., None])[..., 0]


def linear_to_display(linear: Tensor) -> Tensor:
    """Linear colour -> display colour in [0, 1] (gamma 1/2.2, clamped)."""
    return linear.clamp(1e-4, 1.0) ** (1.0 / DISPLAY_GAMMA)


@dataclass
class FrameRender:
    """A rendered frame: the renderer's maps plus the display image [V, H, W, 3]."""

    output: RenderOutput
    image: Tensor


def render_frame(obj: ObjectField, background: BackgroundField | None, frame: int, world_to_cam: Tensor,
                 K: Tensor, width: int, height: int, backend: Backend = "auto", hands: HandField | None = None,
                 hand_sides: tuple[str, ...] | None = None, posed=None, antialias: bool = True,
                 sun: SunLight | None = None) -> FrameRender:
    """Render frame ``frame`` of the object (posed), the hands (if given) and the static background in V views.

    A background with fixed geometry is composited as a precomputed backdrop under the scene
    (the joint render's maps exactly, since it lies behind everything; the median depth and
    distortion to a close approximation, see ``composite.under``); with learnable sizes, or on
    gsplat, it is rendered together with the rest.

    Args:
        world_to_cam: [V, 4, 4]; K: [V, 3, 3] (same dtype/device as the fields).
        hand_sides: The hands present in this frame (default: all of the field's).
        posed: ``hands.posed([frame])`` when the caller has it already.
        antialias: Render with the low-pass compensation (``render(..., antialias=True)``).
        sun: A key light with cast shadows on the object and hands (``sun.SunLight``), if any.
    """
    centres = camera_centres(world_to_cam)
    parts = [obj.splats(frame, centres)]
    if hands is not None and (hand_sides is None or hand_sides):
        parts.append(hands.splats(frame, centres, posed, sides=hand_sides))
    device = world_to_cam.device
    backdrop = None
    if background is not None:
        if background.static and resolve_backend(backend, device) != "gsplat":
            backdrop = background.backdrop(world_to_cam, K, width, height)
        elif background.blend == "normalised":
            raise ValueError("a background with the normalised blend is a precomputed backdrop, which the "
                             "gsplat backend does not take: build it with blend='composited'")
        else:
            parts.append(background.splats(len(world_to_cam)))
    s = Splats.cat(parts)
    if sun is not None:
        s = sun.shade(s)
    out = render(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, world_to_cam, K,
                 width, height, backend=backend, backdrop=backdrop, antialias=antialias)
    return FrameRender(out, linear_to_display(out.color))


def render_reflectance(obj: ObjectField, frame: int, world_to_cam: Tensor, K: Tensor, width: int, height: int,
                       backend: Backend = "auto", hands: HandField | None = None,
                       hand_sides: tuple[str, ...] | None = None, antialias: bool = True) -> RenderOutput:
    """Render the view-independent reflectance (linear albedo) of the object (and hands) on black, V views."""
    s = obj.reflectance_splats(frame, len(world_to_cam))
    if hands is not None and (hand_sides is None or hand_sides):
        s = Splats.cat([s, hands.reflectance_splats(frame, len(world_to_cam), sides=hand_sides)])
    return render(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, world_to_cam, K,
                  width, height, backend=backend, antialias=antialias)

