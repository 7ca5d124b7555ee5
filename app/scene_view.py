"""The 3-D scene the operator sees (viser): the camera image to click, the point cloud, the robot, the object, the
predicted flow coloured by its uncertainty, and the current joint estimate with its 3-sigma spread.

Only drawing lives here; which data arrives when is :mod:`app.server`'s business. Every method is called from one
thread (the app's pusher). Frames: world = robot base (sim.world); the camera's optical frame is OpenCV's (x right,
y down, z forward). viser draws a scene image as a plane whose node frame has +x = image right (+u), +y = image down
(+v), z = 0 (docs/architecture.md), so the image node is posed as an optical frame and a click ray is intersected
with its z = 0 plane.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser
import viser.transforms as vtf
from viser.extras import ViserUrdf

from pipeline import screw
from pipeline.control.controller import StepRecord
from pipeline.control.motion import default_iiwa_urdf
from pipeline.perception.prior import AffordancePrior
from pipeline.robot_interface import RGBDFrame, backproject
from sim.articulated import ArticulatedModel


@dataclass(frozen=True)
class ViewConfig:
    """Where things are drawn."""

    lens_distance: float = 0.1
    """[m] the camera image is a plane this far in front of the robot's camera, filling its field of view: seen from
    the camera (the browser's camera view) it is the feed, flat and whole, and hides the 3-D scene behind it; in the
    free 3-D view it is a small picture at the camera frustum."""
    cloud_stride: int = 5
    """[px] the point cloud keeps every this-many-th pixel in each direction."""
    flow_arrows: int = 150
    """Arrows drawn of the predicted flow."""
    flow_length: float = 0.06
    """[m] length of a flow arrow."""
    axis_length: float = 0.7
    """[m] drawn length of an estimated revolute axis (prismatic: of the direction arrow, half of it)."""
    jpeg_quality: int = 75


def wxyz(R: np.ndarray) -> np.ndarray:
    """(4,) quaternion wxyz (viser's order) of a rotation matrix (3, 3)."""
    return vtf.SO3.from_matrix(R).wxyz


GRASP_RGB = (230, 40, 200)
REVOLUTE_RGB = (30, 110, 255)
"""The estimate's colour for a hinge axis (3-D view and camera image alike)."""
PRISMATIC_RGB = (40, 210, 130)
"""... and for a sliding direction."""


def uncertainty_colours(std: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of per-point flow std (N, 3) [m]: green for the most certain, red for the least
    (relative to this set's range; one colour when all are alike)."""
    s = np.linalg.norm(np.asarray(std, dtype=np.float64), axis=1)
    span = s.max() - s.min()
    a = (s - s.min()) / span if span > 1e-9 else np.full(len(s), 0.5)
    return np.stack([255 * a, 200 * (1 - a) + 40, 60 * np.ones_like(a)], axis=1).astype(np.uint8)


def flow_arrows(prior: AffordancePrior, count: int, length: float) -> tuple[np.ndarray, np.ndarray]:
    """The predicted flow as arrows: (segments (A, 2, 3) [m], world frame, each ``length`` long from its point along
    its flow; colours (A, 3) uint8 by their std, uncertainty_colours) for a fixed random subset of at most ``count``
    of the prior's points (the same subset at every call)."""
    n = len(prior.points_world)
    keep = np.random.default_rng(0).choice(n, min(n, count), replace=False)
    points, flow = prior.points_world[keep], prior.flow_world[keep]
    unit = flow / np.maximum(np.linalg.norm(flow, axis=1, keepdims=True), 1e-12)
    return np.stack([points, points + length * unit], axis=1), uncertainty_colours(prior.std_world[keep])


def axis_lines(record: StepRecord, length: float, sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """The estimated joint as line segments: (mean (1, 2, 3), spread (M, 2, 3)) [m], world frame.

    Revolute: the axis, ``length`` long, centred where it passes closest to the grasp point. Prismatic: the opening
    direction from the grasp point. The spread is the same line for the twist moved ``sigma`` standard deviations
    along each of the covariance's three largest principal directions, both ways (the 3-sigma bounds)."""
    T = record.T_world_base
    grasp = T[:3, 3]
    values, vectors = np.linalg.eigh(0.5 * (record.band_covariance + record.band_covariance.T))
    twists = [record.twist]
    for i in np.argsort(values)[::-1][:3]:
        step = sigma * np.sqrt(max(values[i], 0.0)) * vectors[:, i]
        twists += [record.twist + step, record.twist - step]
    segments = []
    for xi in twists:
        xi_world = screw.adjoint(T) @ xi
        v, w = xi_world[:3], xi_world[3:]
        if record.joint_type == "revolute" and np.linalg.norm(w) > 1e-6:
            direction = w / np.linalg.norm(w)
            point = np.cross(w, v) / (w @ w)  # the axis point closest to the world origin
            point = point + ((grasp - point) @ direction) * direction  # ... moved to the one closest to the grasp
            segments.append([point - 0.5 * length * direction, point + 0.5 * length * direction])
        else:
            direction = v / max(np.linalg.norm(v), 1e-9)
            segments.append([grasp, grasp + 0.5 * length * direction])
    segments = np.asarray(segments, dtype=np.float32)
    return segments[:1], segments[1:]


def image_click_to_pixel(
    ray_origin: np.ndarray, ray_direction: np.ndarray, T_world_image: np.ndarray, size_m: tuple[float, float],
    size_px: tuple[int, int],
) -> tuple[float, float] | None:  # fmt: skip
    """(u, v) [px] where a world ray hits the scene image posed at ``T_world_image`` (4, 4) and drawn ``size_m``
    (width, height) [m] for an image of ``size_px`` (width, height); None if it misses."""
    R, t = T_world_image[:3, :3], T_world_image[:3, 3]
    o = R.T @ (np.asarray(ray_origin, dtype=np.float64) - t)
    d = R.T @ np.asarray(ray_direction, dtype=np.float64)
    if abs(d[2]) < 1e-9:
        return None
    s = -o[2] / d[2]
    if s <= 0:
        return None
    x, y = o[:2] + s * d[:2]
    u, v = (x / size_m[0] + 0.5) * size_px[0], (y / size_m[1] + 0.5) * size_px[1]
    if not (0 <= u < size_px[0] and 0 <= v < size_px[1]):
        return None
    return float(u), float(v)


def nearest_point_on_ray(
    points_world: np.ndarray, ray_origin: np.ndarray, ray_direction: np.ndarray, radius: float = 0.015
) -> np.ndarray | None:
    """(3,) the point of a cloud (N, 3) within ``radius`` [m] of a ray that comes first along it, or None."""
    if len(points_world) == 0:
        return None
    d = np.asarray(ray_direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    rel = points_world - np.asarray(ray_origin, dtype=np.float64)
    along = rel @ d
    across = np.linalg.norm(rel - along[:, None] * d, axis=1)
    near = (across < radius) & (along > 0)
    if not near.any():
        return None
    candidates = np.nonzero(near)[0]
    return points_world[candidates[np.argmin(along[candidates])]]


class RobotView:
    """The robot, drawn by ``viser.extras.ViserUrdf`` from its URDF. A joint update sends only what changes for a
    revolute joint -- its frame's orientation, origin @ rot(axis, q) -- where ``ViserUrdf.update_cfg`` recomputes
    the URDF's forward kinematics and re-sends both pose fields of every joint frame (twice the messages, five
    times the CPU: it cost the simulation thread a fifth of real time). Uses ViserUrdf's joint frames (viser 1.1.1;
    tests/test_app.py checks this agrees with update_cfg)."""

    def __init__(self, server: viser.ViserServer, urdf_path: Path | None = None) -> None:
        """``urdf_path``: the robot's URDF (default: the fixed-base iiwa; a mobile robot's composed URDF,
        pipeline.control.mobile_base, has prismatic joints too: their frames move instead of turning)."""
        self.root = server.scene.add_frame("/robot", show_axes=False)
        """The URDF's root link in the world (:meth:`place`)."""
        self.urdf = ViserUrdf(server, urdf_path if urdf_path is not None else default_iiwa_urdf(),
                              root_node_name="/robot")  # fmt: skip
        names = list(self.urdf.get_actuated_joint_names())
        by_name = {}
        for frame, joint in zip(self.urdf._joint_frames, self.urdf._joint_map_values, strict=True):
            if joint.name in names:
                if joint.type not in ("revolute", "continuous", "prismatic"):
                    raise ValueError(
                        f"RobotView draws revolute and prismatic joints only; {joint.name} is {joint.type}"
                    )
                origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=np.float64)
                by_name[joint.name] = (
                    frame,
                    origin,
                    np.asarray(joint.axis, dtype=np.float64),
                    joint.type == "prismatic",
                )
        self._joints = [by_name[name] for name in names]
        self.urdf.update_cfg(np.zeros(len(names)))  # every frame's full pose once; later only what moves

    def place(self, T_world_root: np.ndarray) -> None:
        """Put the robot's root link at ``T_world_root`` (4, 4) (a mobile robot's sits on the scene's floor)."""
        self.root.wxyz, self.root.position = wxyz(T_world_root[:3, :3]), T_world_root[:3, 3]

    def update(self, q: np.ndarray) -> None:
        """Joint positions (n,) [rad or m], in the URDF's actuated-joint order."""
        for (frame, origin, axis, prismatic), value in zip(self._joints, q, strict=True):
            if prismatic:
                frame.position = origin[:3, 3] + origin[:3, :3] @ axis * value
            else:
                frame.wxyz = wxyz(origin[:3, :3] @ vtf.SO3.exp(axis * value).as_matrix())


class SceneView:
    """The viser scene nodes, created once per loaded scene and updated in place."""

    def __init__(self, server: viser.ViserServer, config: ViewConfig | None = None,
                 robot_urdf: Path | None = None) -> None:  # fmt: skip
        """``robot_urdf``: the robot's URDF (default: the fixed-base iiwa's)."""
        self.server = server
        self.config = config if config is not None else ViewConfig()
        # shadows cost a CPU-rendered browser (WebGL on SwiftShader) more than the rest of the scene together
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.robot = RobotView(server, robot_urdf)
        self._image: viser.ImageHandle | None = None
        self._links: dict[str, viser.FrameHandle] = {}
        self._model: ArticulatedModel | None = None
        self._object: viser.FrameHandle | None = None
        self._trial_nodes: list = []  # flow, grasp point: cleared by the next click or scene
        self._estimate: tuple | None = None  # (mean, spread) line handles, updated in place
        self._force = None
        self._shown_q: np.ndarray | None = None
        self._shown_part_q: np.ndarray | None = None
        self._shown_link_poses: dict[str, np.ndarray] = {}
        self.T_world_image = np.eye(4)
        self.T_world_camera = np.eye(4)
        self.image_size_m = (1.0, 0.75)
        self.image_size_px = (640, 480)
        self.intrinsics_stream = np.array([[480.0, 0, 320], [0, 480, 240], [0, 0, 1]])
        self.stream_size_px = (640, 480)
        self.cloud_world = np.zeros((0, 3), dtype=np.float32)

    # ------------------------------------------------------------------------------------------------ per scene
    @property
    def has_camera(self) -> bool:
        return self._image is not None

    def show_scene(self, model: ArticulatedModel, T_world_object: np.ndarray, pedestal: float,
                   T_world_robot: np.ndarray | None = None) -> None:  # fmt: skip
        """Draw a newly loaded object (its links' meshes, frame O at ``T_world_object`` (4, 4)) on the floor
        ``pedestal`` [m] below the world's origin, the robot's root at ``T_world_robot`` (4, 4; default: the
        world's origin), and clear the last trial."""
        scene = self.server.scene
        self.robot.place(np.eye(4) if T_world_robot is None else T_world_robot)
        self._shown_q = None
        self.clear_trial()
        if self._object is not None:
            self._object.remove()  # and its children
        self._model = model
        self._shown_part_q = None
        if self._image is not None:  # the camera may stand elsewhere in the new scene: placed by its first frame
            self._image.remove()
            self._image = None
        R, t = T_world_object[:3, :3], T_world_object[:3, 3]
        self._object = scene.add_frame("/object", wxyz=wxyz(R), position=t, show_axes=False)
        self._links = {}
        self._shown_link_poses = model.link_poses_O()
        for k, (name, T_O_link) in enumerate(model.link_poses_O().items()):  # each link's frame is a node
            frame = scene.add_frame(f"/object/link{k}", wxyz=wxyz(T_O_link[:3, :3]), position=T_O_link[:3, 3],
                                    show_axes=False)  # fmt: skip
            for j, mesh in enumerate(model.links[name].meshes):
                colour = tuple(int(255 * c) for c in mesh.rgba[:3])
                scene.add_mesh_simple(f"/object/link{k}/mesh{j}", mesh.vertices.astype(np.float32),
                                      mesh.faces.astype(np.uint32), color=colour, flat_shading=True)  # fmt: skip
            self._links[name] = frame
        self.server.scene.add_grid("/floor", width=4.0, height=4.0, position=(0.6, 0.0, -pedestal), cell_size=0.25)

    def show_camera(self, frame: RGBDFrame, click_size_px: tuple[int, int]) -> None:
        """Place the camera frustum and the clickable image for this camera (first frame of a scene). The stream
        ``frame`` may be smaller than the frame clicks are made in, ``click_size_px`` (width, height)."""
        c = self.config
        h, w = frame.rgb.shape[:2]
        K = frame.intrinsics
        d = c.lens_distance
        self.image_size_px = click_size_px
        self.image_size_m = (d * w / K[0, 0], d * h / K[1, 1])  # the pinhole's image at distance d
        offset = np.eye(4)  # the plane's centre: the principal point's offset from the image centre, at depth d
        offset[:3, 3] = (d * (w / 2 - K[0, 2]) / K[0, 0], d * (h / 2 - K[1, 2]) / K[1, 1], d)
        self.T_world_camera = frame.T_world_camera
        self.T_world_image = frame.T_world_camera @ offset
        self.intrinsics_stream = np.asarray(K, dtype=np.float64)
        self.stream_size_px = (w, h)
        fov = 2 * np.arctan2(h / 2, K[1, 1])
        # the frustum marks the camera in the free view; drawn behind the eye, or its lines (which meet at its apex)
        # would fill a browser's camera view
        frustum_at = frame.T_world_camera[:3, 3] - 0.08 * frame.T_world_camera[:3, 2]
        self.server.scene.add_camera_frustum(
            "/camera", fov=float(fov), aspect=w / h, scale=0.04, color=(90, 90, 90),
            wxyz=wxyz(frame.T_world_camera[:3, :3]), position=frustum_at,
        )  # fmt: skip
        self._image = self.server.scene.add_image(
            "/camera_image", frame.rgb, self.image_size_m[0], self.image_size_m[1], format="jpeg",
            jpeg_quality=c.jpeg_quality, wxyz=wxyz(self.T_world_image[:3, :3]), position=self.T_world_image[:3, 3],
            cast_shadow=False, receive_shadow=False,
        )  # fmt: skip

    @property
    def camera_view_far(self) -> float:
        """[m] the far plane of a browser's camera view: twice the image plane's distance, so the 3-D scene behind the
        image is culled rather than drawn and hidden. Drawn, it cost Chromium's software WebGL here 4 frames/s against
        22 without it (1400 x 850); a page that slow falls seconds behind the stream and its clicks reach the app
        late."""
        return 2.0 * self.config.lens_distance

    def default_view(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) (3,) [m] of the free 3-D view: behind and above the robot's camera, looking at the
        scene it shows, the robot and the object in view."""
        T = self.T_world_camera
        behind = T[:3, :3] @ np.array([-0.5, -0.45, -1.2]) + T[:3, 3]
        ahead = T[:3, :3] @ np.array([0.0, 0.05, 1.0]) + T[:3, 3]
        return behind, ahead

    def camera_view(self, canvas_px: tuple[int, int], margin_px: float = 12.0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:  # fmt: skip
        """(position, look_at, up (3,), vertical fov [rad]) of a browser camera at the robot's camera that shows the
        whole camera image as large as a canvas of ``canvas_px`` (width, height) allows, ``margin_px`` clear at its
        sides (the side panel's resize grip overlaps the canvas' edge): its height fills the canvas when the canvas
        is wider than the image, else its width less the margins."""
        T = self.T_world_camera
        K, (w, h) = self.intrinsics_stream, self.stream_size_px
        width, height = max(float(canvas_px[0]), 1.0), max(float(canvas_px[1]), 1.0)
        half_v = max(K[1, 2], h - K[1, 2]) / K[1, 1]  # tangents of the image's half extents, about the axis
        half_u = max(K[0, 2], w - K[0, 2]) / K[0, 0] * width / max(width - 2 * margin_px, 1.0)
        fov = 2 * np.arctan(max(half_v, half_u * height / width))
        return T[:3, 3].copy(), T[:3, 3] + T[:3, 2], -T[:3, 1], float(fov)

    # ------------------------------------------------------------------------------------------------ per frame
    def show_image(self, rgb: np.ndarray) -> None:
        """A new video frame (h, w, 3) uint8 (after show_camera placed the image)."""
        if self._image is not None:
            self._image.image = rgb

    def show_cloud(self, frame: RGBDFrame) -> None:
        """The camera's point cloud, every cloud_stride-th pixel."""
        s = self.config.cloud_stride
        sub = np.zeros(frame.depth.shape, dtype=bool)
        sub[::s, ::s] = True
        valid = sub & (frame.depth > 0)
        points = backproject(frame, valid).astype(np.float32)
        colours = frame.rgb[valid]
        self.cloud_world = points
        self.server.scene.add_point_cloud("/cloud", points, colours, point_size=0.006, point_shape="square")

    def show_state(self, q: np.ndarray, part_q: np.ndarray) -> None:
        """The robot at joints ``q`` (dof,) [rad, m]; the object's parts at ``part_q`` (n,) [rad or m]. Unchanged
        joints are not sent again (each update is a message to every browser)."""
        q, part_q = np.asarray(q, dtype=np.float64), np.asarray(part_q, dtype=np.float64)
        if self._shown_q is None or np.abs(q - self._shown_q).max() > 1e-4:
            self.robot.update(q)
            self._shown_q = q
        model = self._model
        if model is None or part_q.shape != (len(model.parts),):
            return
        if self._shown_part_q is not None and np.abs(part_q - self._shown_part_q).max() < 1e-5:
            return
        for name, T in model.link_poses_O(part_q).items():  # only the links that moved are sent
            shown = self._shown_link_poses.get(name)
            if shown is None or np.abs(T - shown).max() > 1e-6:
                self._links[name].wxyz, self._links[name].position = wxyz(T[:3, :3]), T[:3, 3]
                self._shown_link_poses[name] = T
        self._shown_part_q = part_q

    def show_force(self, T_world_ee: np.ndarray, wrench: np.ndarray, scale: float = 0.01) -> None:
        """The wrist force as a line from the hand, ``scale`` [m per N]."""
        start = T_world_ee[:3, 3]
        segment = np.array([[start, start + scale * np.asarray(wrench[:3])]], dtype=np.float32)
        if self._force is None:
            self._force = self.server.scene.add_line_segments(
                "/force", segment, colors=(240, 160, 0), thickness=4.0, thickness_units="screen"
            )
        else:
            self._force.points = segment

    # ------------------------------------------------------------------------------------------------ per trial
    def show_click(self, grasp_world: np.ndarray, prior: AffordancePrior) -> None:
        """The grasp point, and the predicted flow as arrows coloured by its std."""
        segments, colours = flow_arrows(prior, self.config.flow_arrows, self.config.flow_length)
        segments = segments.astype(np.float32)
        colours = np.repeat(colours[:, None, :], 2, axis=1)
        self.clear_trial()
        self._trial_nodes = [
            self.server.scene.add_line_segments(
                "/flow", segments, colors=colours, thickness=2.0, thickness_units="screen"
            ),
            self.server.scene.add_icosphere("/grasp", radius=0.012, color=GRASP_RGB, position=grasp_world),
        ]

    def clear_trial(self) -> None:
        """Remove the last trial's flow, grasp point and estimate."""
        for node in self._trial_nodes + list(self._estimate or ()):
            node.remove()
        self._trial_nodes, self._estimate = [], None

    def show_estimate(self, record: StepRecord) -> None:
        """The current joint estimate (thick) and its 3-sigma spread (thin)."""
        mean, spread = axis_lines(record, self.config.axis_length)
        colour = REVOLUTE_RGB if record.joint_type == "revolute" else PRISMATIC_RGB
        colours = np.tile(np.array(colour, dtype=np.uint8), (1, 2, 1))
        if self._estimate is None:
            scene = self.server.scene
            self._estimate = (
                scene.add_line_segments("/estimate/mean", mean, colors=colours, thickness=6.0,
                                        thickness_units="screen"),
                scene.add_line_segments("/estimate/sigma3", spread, colors=(160, 190, 255), thickness=1.5,
                                        thickness_units="screen"),
            )  # fmt: skip
        else:
            self._estimate[0].points, self._estimate[0].colors = mean, colours
            self._estimate[1].points = spread
