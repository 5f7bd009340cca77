"""Canonical object mesh by TSDF fusion (open3d VoxelBlockGrid) of object-masked depth maps.

Each (frame, view) depth map is integrated with the camera expressed in the object's canonical
frame (world_to_cam @ object_to_world), so the static-scene machinery builds the moving object.
open3d 0.20's legacy ScalableTSDFVolume integrates nothing (DEPENDENCY-NOTES.md): the tensor
VoxelBlockGrid is used. Its pinhole model ignores distortion, so distorted depth maps are first
resampled to the undistorted pinhole image (nearest neighbour: depth must not be blended).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from tasks.tracking_types import DepthCameras, ObjectMesh, ObservationSource

# The tensor memory manager prints its allocation table at exit when verbosity is Info or more
# (dozens of lines after every run that touched a VoxelBlockGrid); errors still show.
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


@dataclass(frozen=True)
class TsdfConfig:
    """voxel_m: TSDF voxel; trunc_voxels: truncation in voxels; frame_stride: integrate every
    n-th frame; weight_threshold: minimum integrated weight of an extracted surface; mask_threshold:
    object probability kept; depth_max_m: ignore depth beyond it."""

    voxel_m: float = 0.003
    trunc_voxels: float = 4.0
    frame_stride: int = 3
    weight_threshold: float = 3.0
    mask_threshold: float = 0.5
    depth_max_m: float = 3.0
    block_count: int = 20000

    def to_attrs(self) -> dict:
        return asdict(self)


def _undistort_maps(cameras: DepthCameras) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Per view: cv2.remap maps from the undistorted pinhole image (same K) to the distorted one."""
    maps: list[tuple[np.ndarray, np.ndarray] | None] = []
    for v in range(cameras.n_views):
        if np.any(cameras.dist[v] != 0):
            maps.append(cv2.initUndistortRectifyMap(cameras.K[v], cameras.dist[v], None, cameras.K[v],
                                                    (cameras.width, cameras.height), cv2.CV_32FC1))
        else:
            maps.append(None)
    return maps


def integrate_tsdf(source: ObservationSource, object_to_world: np.ndarray, config: TsdfConfig = TsdfConfig(),
                   frames: np.ndarray | None = None) -> ObjectMesh:
    """Fuse frames (default every ``frame_stride``-th; pass e.g. only accepted ICP frames) into a
    canonical mesh. object_to_world: [N, 4, 4]."""
    cams = source.cameras
    device = o3c.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=config.voxel_m, block_resolution=8, block_count=config.block_count, device=device)
    trunc = config.trunc_voxels * config.voxel_m
    maps = _undistort_maps(cams)
    intrinsics = [o3c.Tensor(cams.K[v], o3c.float64) for v in range(cams.n_views)]
    frames = np.arange(0, len(object_to_world), config.frame_stride) if frames is None else np.asarray(frames)
    skipped = 0
    for f in frames:
        obs = source.frame(int(f))
        for v in range(cams.n_views):
            depth = np.where(obs.mask_prob[v] >= config.mask_threshold, obs.depth[v], 0).astype(np.float32)
            if not depth.any():
                continue
            if maps[v] is not None:
                depth = cv2.remap(depth, maps[v][0], maps[v][1], cv2.INTER_NEAREST)
            image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
            extrinsic = o3c.Tensor(cams.world_to_cam[v] @ object_to_world[f], o3c.float64)
            try:
                blocks = grid.compute_unique_block_coordinates(
                    image, intrinsics[v], extrinsic, 1.0, config.depth_max_m, trunc_voxel_multiplier=config.trunc_voxels)
            except RuntimeError:  # open3d raises when no depth pixel lands in range (a few stray pixels)
                skipped += 1
                continue
            grid.integrate(blocks, image, intrinsics[v], extrinsic, 1.0, config.depth_max_m,
                           trunc_voxel_multiplier=config.trunc_voxels)
    attrs = {"frames_integrated": int(len(frames)), "views_without_blocks": skipped, "truncation_m": trunc,
             **config.to_attrs()}
    try:
        mesh = grid.extract_triangle_mesh(weight_threshold=config.weight_threshold).to_legacy()
    except RuntimeError:  # open3d raises instead of returning an empty mesh when nothing passed
        return ObjectMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)),
                          {**attrs, "empty_reason": "no voxel reached the weight threshold"})
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return ObjectMesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64),
                      np.asarray(mesh.vertex_normals, np.float64), attrs)


def write_ply(mesh: ObjectMesh, path: Path) -> Path:
    """Binary PLY with vertex normals."""
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                       o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    legacy.vertex_normals = o3d.utility.Vector3dVector(mesh.vertex_normals)
    path.parent.mkdir(parents=True, exist_ok=True)
    if len(mesh.vertices) == 0:
        raise ValueError(f"{path}: the mesh is empty ({mesh.meta.get('empty_reason', 'no vertices')})")
    if not o3d.io.write_triangle_mesh(str(path), legacy, write_ascii=False):
        raise OSError(f"{path}: open3d could not write the mesh")
    return path
