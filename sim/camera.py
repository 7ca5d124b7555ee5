"""The simulated RGB-D camera of the world: a RealSense-D435-like camera rendered by SAPIEN, at its full resolution
(clicks) or scaled down, read at once or staged and collected later.

Rendering is asynchronous in SAPIEN: ``take_picture`` hands the frame to the renderer's own threads (lavapipe's on
this machine) and returns in ~0.1 ms; reading a picture waits for it. :meth:`SimCamera.stage` and
:meth:`SimCamera.collect` split the two, so the cell's stream renders while its physics and controller step on
(sim.cell), and only the copy of a finished picture (~1.5 ms at 640 x 480) is left on the physics thread.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sapien

from pipeline.recording.camera import CameraRecordConfig, camera_fields, depth_fields
from pipeline.robot_interface import RGBDFrame, RobotDecorator, RobotInterface

OPENCV_IN_ENTITY = np.array([[0, 0, 1.0, 0], [-1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])
"""The OpenCV optical frame (x right, y down, z forward) in SAPIEN's camera entity frame (x forward, y left, z up)."""


@dataclass(frozen=True)
class CameraConfig:
    """A RealSense-D435-like colour + depth camera, fixed in the world."""

    width: int = 640
    height: int = 480
    fx: float = 615.0  # [px]
    fy: float = 615.0  # [px]
    cx: float = 320.0  # [px]
    cy: float = 240.0  # [px]
    near: float = 0.1  # [m]
    far: float = 4.0  # [m]
    position: tuple[float, float, float] = (-0.1, 1.1, 1.05)  # [m] beside and above the robot, to its left
    look_at: tuple[float, float, float] = (0.75, 0.0, 0.15)  # [m]


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) the SAPIEN camera entity pose (x forward, y left, z up) at ``eye`` (3,) [m] looking at ``target`` (3,)
    [m], z up. ValueError when the two are one point or the view is straight up or down."""
    eye, target = (np.asarray(p, dtype=np.float64).reshape(3) for p in (eye, target))
    length = np.linalg.norm(target - eye)
    if length < 1e-6 or np.linalg.norm(np.cross([0.0, 0.0, 1.0], target - eye)) < 1e-6 * length:
        raise ValueError(f"cannot look from {eye} at {target} (the same point, or straight up or down)")
    forward = (target - eye) / length
    left = np.cross([0.0, 0.0, 1.0], forward)
    left /= np.linalg.norm(left)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([forward, left, np.cross(forward, left)])
    T[:3, 3] = eye
    return T


def _sapien_pose(T: np.ndarray) -> sapien.Pose:
    return sapien.Pose(T.astype(np.float32))


def _colour(camera) -> np.ndarray:
    """(H, W, 3) uint8 of a camera's last picture."""
    return (np.clip(np.asarray(camera.get_picture("Color"))[..., :3], 0, 1) * 255).astype(np.uint8)


class SimCamera:
    """The camera ``config`` in ``scene``. ``before_render()`` runs before every picture (the world moves the
    gripper's visual onto the hand)."""

    def __init__(self, scene, config: CameraConfig, before_render: Callable[[], None] = lambda: None) -> None:
        self.scene, self.config, self._before_render = scene, config, before_render
        self._cameras: dict[float, object] = {}  # per scale: a SAPIEN camera (made on first use)
        self._pictures = 0  # pictures taken, of any camera (stage's tickets)
        self._at(1.0)

    def read(self, segmentation: bool = True, scale: float = 1.0) -> RGBDFrame:
        """The RGB-D frame; with ``segmentation`` the simulator's ground-truth ids too (a few ms more). ``scale``
        < 1 renders a smaller image from the same viewpoint (intrinsics scaled alike)."""
        return self._frame(self._take(scale), scale, segmentation)

    def read_colour(self, scale: float = 1.0) -> np.ndarray:
        """(H, W, 3) uint8 the colour image alone at ``scale`` (depth and ids cost a third more)."""
        return _colour(self._take(scale))

    def stage(self, scale: float = 1.0) -> tuple[float, int]:
        """Start rendering at ``scale`` as the scene is now, without waiting; returns the picture's ticket for
        :meth:`collect`."""
        self._take(scale)
        return scale, self._pictures

    def collect(self, ticket: tuple[float, int], depth: bool) -> RGBDFrame | np.ndarray | None:
        """The picture :meth:`stage` started (waiting for it if not rendered yet): the RGB-D frame with ``depth``,
        else the colour image (H, W, 3) uint8; None when a picture was taken since (a click's frame): the scene's
        render state moved on, and SAPIEN would warn of a picture without its update."""
        scale, serial = ticket
        if self._pictures != serial:
            return None
        camera = self._at(scale)
        return self._frame(camera, scale, segmentation=False) if depth else _colour(camera)

    def aim(self, position: np.ndarray, target: np.ndarray) -> CameraConfig:
        """Move the camera to ``position`` (3,) [m] looking at ``target`` (3,) [m], z up; returns the new config."""
        T = look_at(position, target)  # raises on a view it cannot take
        self.config = CameraConfig(**{**self.config.__dict__, "position": tuple(T[:3, 3]),
                                      "look_at": tuple(np.asarray(target, dtype=np.float64).reshape(3))})  # fmt: skip
        for camera in self._cameras.values():
            camera.set_entity_pose(_sapien_pose(T))
        return self.config

    def _frame(self, camera, scale: float, segmentation: bool) -> RGBDFrame:
        rgb = _colour(camera)
        position = np.asarray(camera.get_picture("Position"))  # OpenGL camera space: z points backward
        ids = np.asarray(camera.get_picture("Segmentation"))[..., 1].astype(np.int32) if segmentation else None
        depth = np.where(position[..., 3] < 1, -position[..., 2], 0.0).astype(np.float32)
        c = self.config
        K = np.array([[c.fx * scale, 0, c.cx * scale], [0, c.fy * scale, c.cy * scale], [0, 0, 1.0]])
        T_entity = camera.get_entity_pose().to_transformation_matrix().astype(np.float64)
        return RGBDFrame(rgb=rgb, depth=depth, intrinsics=K, T_world_camera=T_entity @ OPENCV_IN_ENTITY,
                         segmentation=ids)  # fmt: skip

    def _take(self, scale: float):
        camera = self._at(scale)
        self._before_render()
        self.scene.update_render()
        camera.take_picture()
        self._pictures += 1
        return camera

    def _at(self, scale: float):
        """The SAPIEN camera rendering at ``scale`` of the configured resolution (made on first use)."""
        if scale in self._cameras:
            return self._cameras[scale]
        if not 0.1 <= scale <= 1.0:
            raise ValueError(f"camera scale must be in [0.1, 1], got {scale}")
        c = self.config
        width, height = int(round(c.width * scale)), int(round(c.height * scale))
        camera = self.scene.add_camera("rgbd" if scale == 1.0 else f"rgbd x{scale}", width, height, 1.0, c.near, c.far)
        camera.set_focal_lengths(c.fx * scale, c.fy * scale)
        camera.set_principal_point(c.cx * scale, c.cy * scale)
        camera.set_entity_pose(_sapien_pose(look_at(np.array(c.position), np.array(c.look_at))))
        self._cameras[scale] = camera
        return camera


class CameraRecorder:
    """The camera into an episode while a trial runs (pipeline.recording.camera): after each physics step, at the
    config's rate of robot time, a picture is staged -- rendered on SAPIEN's threads while the physics steps on --
    and written as a ``camera`` event (a ``depth`` event too, every ``depth_period``) when the next is staged, or at
    :meth:`flush`. Each event's ``t`` is the robot time its picture shows (``clock()`` [s] when it was staged)."""

    def __init__(self, camera: SimCamera, sink, clock: Callable[[], float], config: CameraRecordConfig) -> None:
        self.camera, self._sink, self._clock, self.config = camera, sink, clock, config
        self._staged: tuple[tuple[float, int], float, bool] | None = None  # (ticket, t, with depth)
        self._next_frame = 0.0
        self._next_depth = 0.0
        self.frames = 0
        """Colour frames written so far."""

    def after_step(self) -> None:
        t = self._clock()
        if t < self._next_frame - 1e-9:
            return
        self._next_frame += 1.0 / self.config.fps
        if self._next_frame <= t:  # fell behind (the clock jumped): the next frame a period from now
            self._next_frame = t + 1.0 / self.config.fps
        self.flush()
        depth = t >= self._next_depth - 1e-9
        if depth:
            self._next_depth = t + self.config.depth_period
        self._staged = (self.camera.stage(self.config.scale), t, depth)

    def flush(self) -> None:
        """Write the staged picture, if any (waiting for it to render)."""
        if self._staged is None:
            return
        (ticket, t, depth), self._staged = self._staged, None
        picture = self.camera.collect(ticket, depth)
        if picture is None:  # another picture was taken since (a re-grasp's frame): this one is gone
            return
        rgb = picture.rgb if depth else picture
        self._sink("camera", t=t, **camera_fields(rgb, self.config.jpeg_quality))
        self.frames += 1
        if depth:
            self._sink("depth", t=t, **depth_fields(picture.depth, picture.intrinsics, picture.T_world_camera))


class CameraRecordingRobot(RobotDecorator):
    """``robot`` with the world's camera recorded (:class:`CameraRecorder`) after every step."""

    def __init__(self, robot: RobotInterface, recorder: CameraRecorder) -> None:
        super().__init__(robot)
        self.recorder = recorder

    def step(self) -> None:
        self.robot.step()
        self.recorder.after_step()
