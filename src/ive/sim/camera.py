"""The simulator's cameras: near-orthographic pinhole models rendered by PyBullet's TinyRenderer.

A `CameraConfig` says where a camera is; `CameraModel` turns it into the view/projection matrices
PyBullet renders with *and* the OpenCV intrinsics K and `world_from_camera` pose derived from those
same matrices, so `ive.world.CameraView.pixels_to_world` inverts the rendering exactly. Depth is
converted from PyBullet's non-linear OpenGL depth buffer to metric z-depth along the optical axis.

The table is not rasterised: TinyRenderer's cost grows with the pixels a triangle covers, and a
table filling the image cost more than every object on it (`benchmarks/bench_sim.py` times the views).
Instead each camera precomputes a *backdrop* (the table plane's exact depth by ray-plane
intersection, and its colour, the workspace drawn lighter) and fills it into every pixel where no
object was drawn. The projection is shifted half a pixel so that TinyRenderer samples pixel
centres (`_sample_pixel_centres`), which makes the intrinsics exact. This module knows nothing of
objects, agents or the oracle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ive.world import BACKGROUND_ID, DEFAULT_WORKSPACE, CameraView, Workspace

from ._bullet import pybullet as p

TABLE_RGB = (107, 92, 77)
WORKSPACE_RGB = (158, 148, 133)


@dataclass(frozen=True)
class CameraConfig:
    """A camera looking at `target` from `distance` metres, at `elevation` degrees above the table.

    `azimuth` is the direction (degrees about z, from +x) from the target to the camera; `up` is the
    world direction that appears upward in the image. `view_height` is the height (m) of the region
    seen at the target distance: far away with a narrow field of view, the camera is near-orthographic
    as in VimaBench. Default image size is VimaBench's 128 x 256.
    """

    name: str
    target: tuple[float, float, float] = (0.5, 0.0, 0.0)
    distance: float = 10.0
    elevation: float = 90.0
    azimuth: float = 0.0
    up: tuple[float, float, float] = (-1.0, 0.0, 0.0)
    view_height: float = 0.5
    height: int = 128
    width: int = 256
    depth_range: float = 1.0

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError(f"camera {self.name!r}: image must be at least 8 x 8, got {self.height} x {self.width}")
        if self.distance <= self.depth_range:
            raise ValueError(
                f"camera {self.name!r}: distance {self.distance} must exceed depth_range {self.depth_range}"
            )


def top_camera(height: int = 128, width: int = 256) -> CameraConfig:
    """Straight down on the workspace: rows follow x (0.25 -> 0.75 m), columns follow y (-0.5 -> 0.5 m)."""
    return CameraConfig("top", height=height, width=width, view_height=0.5 * _aspect_pad(height, width))


def front_camera(height: int = 128, width: int = 256) -> CameraConfig:
    """From beyond the far edge (x > 0.75 m), 45 degrees above the table, looking back at the robot."""
    return CameraConfig(
        "front",
        target=(0.5, 0.0, 0.03),
        distance=6.0,
        elevation=45.0,
        azimuth=0.0,
        up=(0.0, 0.0, 1.0),
        view_height=0.56 * _aspect_pad(height, width),
        height=height,
        width=width,
    )


def resized(config: CameraConfig, height: int, width: int) -> CameraConfig:
    """The same camera with an image of `height` x `width`: same pose and vertical view, grown where the new
    image is narrower than the old so that it still shows the whole width the old one did."""
    narrower = (config.width / config.height) / (width / height)
    view_height = config.view_height * max(1.0, narrower)
    return replace(config, height=height, width=width, view_height=view_height)


def _aspect_pad(height: int, width: int) -> float:
    """Grow the vertical view when the image is narrower than 1:2, so the 1 m-wide table still fits."""
    return max(1.0, 2.0 * height / width)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Matrices for PyBullet and the matching OpenCV camera model, derived once from a `CameraConfig`."""

    config: CameraConfig
    view_matrix: tuple[float, ...]
    projection_matrix: tuple[float, ...]
    intrinsics: np.ndarray
    world_from_camera: np.ndarray
    near: float
    far: float
    backdrop_rgb: np.ndarray
    backdrop_depth: np.ndarray

    @classmethod
    def from_config(cls, config: CameraConfig, workspace: Workspace = DEFAULT_WORKSPACE) -> CameraModel:
        eye = _eye_position(config)
        view = p.computeViewMatrix(cameraEyePosition=eye, cameraTargetPosition=config.target, cameraUpVector=config.up)
        fov = math.degrees(2 * math.atan(config.view_height / 2 / config.distance))
        near, far = config.distance - config.depth_range, config.distance + config.depth_range
        aspect = config.width / config.height
        projection = p.computeProjectionMatrixFOV(fov=fov, aspect=aspect, nearVal=near, farVal=far)
        intrinsics, pose = _intrinsics(projection, config), _pose(view)
        projection = _sample_pixel_centres(projection, config.width, config.height)
        rgb, depth = _backdrop(config, intrinsics, pose, workspace, far)
        return cls(config, tuple(view), tuple(projection), intrinsics, pose, near, far, rgb, depth)

    def render(self, client: int, object_of_body: np.ndarray) -> CameraView:
        """Render RGB, metric depth and object-id segmentation with the TinyRenderer (headless, CPU).

        `object_of_body[body_id + 1]` is the object id shown for a body (`BACKGROUND_ID` for none).
        """
        c = self.config
        _, _, rgba, depth_buffer, body_ids = p.getCameraImage(
            c.width,
            c.height,
            viewMatrix=self.view_matrix,
            projectionMatrix=self.projection_matrix,
            renderer=p.ER_TINY_RENDERER,
            shadow=0,
            lightDirection=(0.4, 0.3, 1.0),
            physicsClientId=client,
        )
        ids = np.reshape(body_ids, (c.height, c.width)).astype(np.int64)
        ids = np.clip(ids, -1, len(object_of_body) - 2)
        segmentation = object_of_body[ids + 1].astype(np.int32)
        empty = segmentation == BACKGROUND_ID
        rgb = np.reshape(rgba, (c.height, c.width, 4))[:, :, :3].astype(np.uint8)
        rgb[empty] = self.backdrop_rgb[empty]
        depth = self.metric_depth(np.reshape(depth_buffer, (c.height, c.width)))
        depth[empty] = self.backdrop_depth[empty]
        return CameraView(c.name, rgb, depth, segmentation, self.intrinsics.copy(), self.world_from_camera.copy())

    def metric_depth(self, depth_buffer: np.ndarray) -> np.ndarray:
        """OpenGL depth buffer d in [0, 1] to z-depth: z = far * near / (far - (far - near) * d)."""
        d = np.asarray(depth_buffer, dtype=np.float64)
        return (self.far * self.near / (self.far - (self.far - self.near) * d)).astype(np.float32)


def _backdrop(
    config: CameraConfig, intrinsics: np.ndarray, world_from_camera: np.ndarray, workspace: Workspace, far: float
) -> tuple[np.ndarray, np.ndarray]:
    """Colour and z-depth of the table plane z = table_z in every pixel (depth `far` where it is not seen)."""
    rows, cols = np.mgrid[0 : config.height, 0 : config.width]
    rays = np.stack(
        [
            (cols + 0.5 - intrinsics[0, 2]) / intrinsics[0, 0],
            (rows + 0.5 - intrinsics[1, 2]) / intrinsics[1, 1],
            np.ones(rows.shape),
        ],
        axis=-1,
    )
    rotation, origin = world_from_camera[:3, :3], world_from_camera[:3, 3]
    down = rays @ rotation[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (workspace.table_z - origin[2]) / down
    seen = np.isfinite(z) & (z > 0) & (z < far)
    depth = np.where(seen, z, far).astype(np.float32)
    points = origin + (rays * depth[..., None]) @ rotation.T
    inside = seen & workspace.contains(points[..., 0], points[..., 1])
    rgb = np.empty((config.height, config.width, 3), dtype=np.uint8)
    rgb[:] = TABLE_RGB
    rgb[inside] = WORKSPACE_RGB
    rgb[~seen] = (200, 200, 200)
    return rgb, depth


def _eye_position(config: CameraConfig) -> tuple[float, float, float]:
    el, az = math.radians(config.elevation), math.radians(config.azimuth)
    tx, ty, tz = config.target
    d = config.distance
    return (tx + d * math.cos(el) * math.cos(az), ty + d * math.cos(el) * math.sin(az), tz + d * math.sin(el))


def _intrinsics(projection: tuple[float, ...], config: CameraConfig) -> np.ndarray:
    """K from an OpenGL projection matrix (column-major): fx = P00 W / 2, fy = P11 H / 2, centre at W/2, H/2."""
    m = np.reshape(projection, (4, 4)).T
    fx = m[0, 0] * config.width / 2
    fy = m[1, 1] * config.height / 2
    return np.array([[fx, 0.0, config.width / 2], [0.0, fy, config.height / 2], [0.0, 0.0, 1.0]])


def _sample_pixel_centres(projection: tuple[float, ...], width: int, height: int) -> tuple[float, ...]:
    """The projection shifted half a pixel so TinyRenderer samples pixel centres, as `intrinsics` assume.

    TinyRenderer samples each pixel at an integer corner of its raster (x = col, y = H - 1 - row, y up)
    rather than at the centre, which shifts the image half a pixel (2 mm in the top view) from the
    textbook camera. Adding 1/W to NDC x and 1/H to NDC y (as a term in z) cancels that, so back-projected
    object pixels land on the object's surface (`ive.testing.check_robot` checks the round trip).
    """
    m = list(projection)  # column-major: element (row r, column c) is m[4 * c + r]
    m[8] += 1.0 / width
    m[9] += 1.0 / height
    return tuple(m)


def _pose(view: tuple[float, ...]) -> np.ndarray:
    """world_from_camera in the OpenCV convention from an OpenGL view matrix (camera x right, y up, z back)."""
    camera_from_world_gl = np.reshape(view, (4, 4)).T
    gl_to_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    return np.linalg.inv(camera_from_world_gl) @ gl_to_cv


__all__ = ["BACKGROUND_ID", "CameraConfig", "CameraModel", "front_camera", "resized", "top_camera"]
