"""The bimanual YAM station from I2RT's `dreamscale-i2rt` wheel, made simulable: position actuators with I2RT's
gains, gravity compensation, base/link1 contact excludes, a table, white walls, lights and the three D405
cameras. Physics at 240 Hz, control at 30 Hz; actions and states in the data's 14-D layout."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib.resources import files
from pathlib import Path

import mujoco
import numpy as np

from abc_core import layout
from abc_core.layout import SIDES
from abc_core.sim.meshes import light_mesh

MODEL = "robot_models/station/yam_station_linear_4310_d405/yam_station_linear_4310_d405.xml"
GRIPPER_STROKE = 0.04695  # finger slide range (m); gripper 1.0 = fully open
KP = (80.0, 80.0, 80.0, 10.0, 10.0, 10.0)  # i2rt/robots/config/yam_v1.yml
KD = (5.0, 5.0, 5.0, 1.5, 1.5, 1.5)
GRIPPER_KP, GRIPPER_KD = 200.0, 10.0
CAMERAS = {"top": "top_camera", "left": "left_camera", "right": "right_camera"}  # role -> camera frame body
D405_FOVY = 58.0
# Grip pads on each finger's inner face near the tip, in the tool-point frame (z = approach, y = closing axis) of a
# fully open gripper. The finger meshes' convex hulls swallow the space between the fingers (an open gripper
# would leave 13 mm), so the meshes are drawn but the pads do the touching.
PAD_HALF = (0.012, 0.004, 0.022)  # across the finger, thickness, along the finger
PAD_CENTRE = (0.0, GRIPPER_STROKE + PAD_HALF[1], -0.024)
PAD_FRICTION = (1.5, 0.02, 0.002)
LIGHT_GROUP, FULL_GROUP = 1, 2  # geom groups of the light mesh twins (fast profile) and I2RT's meshes (quality)
TABLE_TOP = 0.0  # the arm bases stand on the table surface
CENTRE_Y = -0.305  # the model puts the left base at y = 0 and the right one 0.61 m away
HOME = np.r_[0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 1.0, 0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 1.0]  #: both arms raised, open


def model_path() -> Path:
    return Path(str(files("i2rt") / MODEL))


@lru_cache(maxsize=1)
def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the 14-D action: each arm joint's range in I2RT's station model (the real arms' limits),
    grippers [0, 1]."""
    model = mujoco.MjSpec.from_file(str(model_path())).compile()
    lower, upper = np.zeros(layout.DIM), np.ones(layout.DIM)
    for side, arm in zip(SIDES, (layout.LEFT_ARM, layout.RIGHT_ARM), strict=True):
        ranges = np.array([model.joint(f"{side}_joint{i + 1}").range for i in range(layout.ARM_JOINTS)])
        lower[arm], upper[arm] = ranges[:, 0], ranges[:, 1]
    return lower, upper


@dataclass(frozen=True)
class StationConfig:
    image_size: int = layout.IMAGE_SIZE  #: square camera images
    profile: str = "fast"  #: "fast": no shadows, reflections or MSAA; "quality": all of them
    timestep: float = 1 / 240  #: physics step (s)
    substeps: int = 8  #: physics steps per 30 Hz control step

    def __post_init__(self):
        if self.profile not in ("fast", "quality"):
            raise ValueError(f"profile {self.profile!r}: expected 'fast' or 'quality'")
        if abs(self.timestep * self.substeps - 1 / layout.FPS) > 1e-9:
            raise ValueError(f"timestep {self.timestep} × substeps {self.substeps} must equal 1/{layout.FPS} s")


@lru_cache(maxsize=1)
def _pad_frames() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each finger body -> (position, quaternion) of its grip pad in that body's frame."""
    model = mujoco.MjSpec.from_file(str(model_path())).compile()
    data = mujoco.MjData(model)
    for side in SIDES:
        for j in (7, 8):
            data.qpos[model.joint(f"{side}_joint{j}").qposadr[0]] = GRIPPER_STROKE
    mujoco.mj_kinematics(model, data)
    frames = {}
    for side in SIDES:
        tcp = data.site(f"tcp_{side}")
        tcp_rot = tcp.xmat.reshape(3, 3)
        for finger, sign in (("tip_left", 1), ("tip_right", -1)):
            body = data.body(f"{side}_{finger}")
            body_rot = body.xmat.reshape(3, 3)
            centre = tcp.xpos + tcp_rot @ (PAD_CENTRE[0], sign * PAD_CENTRE[1], PAD_CENTRE[2])
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, (body_rot.T @ tcp_rot).ravel())
            frames[f"{side}_{finger}"] = body_rot.T @ (centre - body.xpos), quat
    return frames


def build_spec(config: StationConfig = StationConfig()) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(model_path()))
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for body in spec.bodies:
        if body.name.startswith(SIDES):
            body.gravcomp = 1.0  # the real arms hold their pose; without this they sag ~10 cm
    for side in SIDES:
        # I2RT's base/link1 exclude, and no other self-collision: the links' convex hulls overlap where the real
        # links clear each other (link4 against the gripper would block the wrist), and closed pads touch.
        arm = [b.name for b in spec.bodies if b.name.startswith(f"{side}_") and b.name != f"{side}_camera"]
        for i, first in enumerate(arm):
            for second in arm[i + 1:]:
                spec.add_exclude(bodyname1=first, bodyname2=second)
        for i in range(6):
            act = spec.add_actuator(name=f"{side}_joint{i + 1}", target=f"{side}_joint{i + 1}",
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=KP[i], kv=KD[i])
            act.ctrlrange = spec.joint(f"{side}_joint{i + 1}").range
            act.ctrllimited = True
        act = spec.add_actuator(name=f"{side}_gripper", target=f"{side}_joint7", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=GRIPPER_KP, kv=GRIPPER_KD)
        act.ctrlrange, act.ctrllimited = [0.0, GRIPPER_STROKE], True
    _add_light_meshes(spec)
    for name, (pos, quat) in _pad_frames().items():
        finger = spec.body(name)
        for geom in finger.geoms:
            geom.contype = geom.conaffinity = 0
        finger.add_geom(name=f"{name}_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=PAD_HALF, pos=pos, quat=quat,
                        friction=PAD_FRICTION, condim=4, rgba=[0.15, 0.15, 0.15, 1], group=3)
    for role, body in CAMERAS.items():
        # The frame bodies are ROS optical frames (z forward, y down); a MuJoCo camera looks along -z, y up.
        spec.body(body).add_camera(name=role, quat=[0, 1, 0, 0], fovy=D405_FOVY)
    world = spec.worldbody
    white = [0.93, 0.93, 0.92, 1]
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0, 0, -0.75],
                   rgba=[0.5, 0.5, 0.5, 1])
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.9, 0.02],
                   pos=[0.35, CENTRE_Y, TABLE_TOP - 0.02], rgba=[0.55, 0.42, 0.3, 1], friction=[1.0, 0.01, 0.001])
    for name, pos, size in (("wall_back", [1.2, CENTRE_Y, 0.3], [0.02, 1.3, 1.05]),
                            ("wall_left", [0.35, CENTRE_Y + 1.3, 0.3], [0.9, 0.02, 1.05]),
                            ("wall_right", [0.35, CENTRE_Y - 1.3, 0.3], [0.9, 0.02, 1.05])):
        world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos, rgba=white, contype=0,
                       conaffinity=0)
    world.add_light(name="key", pos=[0.3, CENTRE_Y, 2.0], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7],
                    castshadow=config.profile == "quality")
    world.add_light(name="fill", pos=[-0.5, CENTRE_Y + 0.8, 1.5], dir=[0.5, -0.5, -1], diffuse=[0.35, 0.35, 0.35],
                    castshadow=False)
    spec.visual.global_.offwidth = spec.visual.global_.offheight = max(640, config.image_size)
    if config.profile == "fast":
        spec.visual.quality.shadowsize = 0
        spec.visual.quality.offsamples = 0
    else:
        spec.visual.quality.shadowsize = 2048
        spec.visual.quality.offsamples = 4
    return spec


def _add_light_meshes(spec: mujoco.MjSpec) -> None:
    """Give every mesh geom a light visual twin (geom group 1, no contacts, no mass) and move the original to
    group 2: the fast profile draws the twins, the quality profile the originals; physics is the same in both."""
    root = model_path().parent / spec.meshdir
    for mesh in list(spec.meshes):
        vertices, faces = light_mesh(str((root / mesh.file).resolve()))
        light = spec.add_mesh(name=f"{mesh.name}_light", uservert=(vertices * mesh.scale).ravel().tolist(),
                              userface=faces.ravel().tolist())
        light.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    for geom in [g for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]:
        twin = geom.parent.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{geom.meshname}_light",
                                    pos=geom.pos, quat=geom.quat, material=geom.material, rgba=geom.rgba,
                                    contype=0, conaffinity=0, group=LIGHT_GROUP, density=0)
        twin.mass = 0
        geom.group = FULL_GROUP


class Station:
    """A compiled station: `reset`, `step(action14)` at 30 Hz, `state()` and `render()` in the data's layout."""

    def __init__(self, config: StationConfig = StationConfig(), spec: mujoco.MjSpec | None = None):
        self.config = config
        self.spec = spec or build_spec(config)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self._arm_qpos = [self.model.joint(f"{s}_joint{i + 1}").qposadr[0] for s in SIDES for i in range(6)]
        self._finger_qpos = [self.model.joint(f"{s}_joint7").qposadr[0] for s in SIDES]
        self._mirror_qpos = [self.model.joint(f"{s}_joint8").qposadr[0] for s in SIDES]  # coupled to joint7
        self._renderer: mujoco.Renderer | None = None
        self._scene_option = mujoco.MjvOption()
        if config.profile == "fast":
            self._scene_option.flags[mujoco.mjtVisFlag.mjVIS_TEXTURE] = 0  # flat colours draw faster
        self._scene_option.geomgroup[:] = 0
        self._scene_option.geomgroup[[0, LIGHT_GROUP if config.profile == "fast" else FULL_GROUP]] = 1
        self._scene_option.sitegroup[:] = 0  # TCP markers are for debugging, not for the cameras

    def reset(self, joints14: np.ndarray | None = None) -> None:
        mujoco.mj_resetData(self.model, self.data)
        if joints14 is not None:
            self.set_joints(joints14)
        mujoco.mj_forward(self.model, self.data)

    def set_joints(self, joints14: np.ndarray) -> None:
        """Place both arms (and fingers) at `joints14` at rest, with the actuators holding there."""
        q = np.asarray(joints14, dtype=np.float64)
        arms = np.r_[q[layout.LEFT_ARM], q[layout.RIGHT_ARM]]
        self.data.qpos[self._arm_qpos] = arms
        stroke = q[list(layout.GRIPPER_INDICES)] * GRIPPER_STROKE
        self.data.qpos[self._finger_qpos] = self.data.qpos[self._mirror_qpos] = stroke
        self.data.qvel[:] = 0
        self.data.ctrl[:] = self._ctrl(q)
        mujoco.mj_forward(self.model, self.data)

    @staticmethod
    def _ctrl(action14: np.ndarray) -> np.ndarray:
        a = np.asarray(action14, dtype=np.float64)
        g = np.clip(a[list(layout.GRIPPER_INDICES)], 0.0, 1.0) * GRIPPER_STROKE
        return np.r_[a[layout.LEFT_ARM], g[0], a[layout.RIGHT_ARM], g[1]]

    def step(self, action14: np.ndarray) -> None:
        """Absolute joint targets for one 30 Hz step (gripper in [0, 1], 1 = open)."""
        self.data.ctrl[:] = self._ctrl(action14)
        mujoco.mj_step(self.model, self.data, nstep=self.config.substeps)

    def state(self) -> np.ndarray:
        q = self.data.qpos
        grip = q[self._finger_qpos] / GRIPPER_STROKE
        return np.r_[q[self._arm_qpos[:6]], grip[0], q[self._arm_qpos[6:]], grip[1]]

    def environment_state(self) -> np.ndarray:
        """(7 × free objects,): every free-floating object's position and unit quaternion (w ≥ 0: q and −q are one
        rotation), in model order. Privileged: a real robot does not observe it; the data may record it as LeRobot
        records `observation.environment_state`, for training targets only."""
        parts = []
        for j in np.flatnonzero(self.model.jnt_type == mujoco.mjtJoint.mjJNT_FREE):
            adr = self.model.jnt_qposadr[j]
            pos, quat = self.data.qpos[adr: adr + 3], self.data.qpos[adr + 3: adr + 7]
            parts += [pos, quat * (1.0 if quat[0] >= 0 else -1.0)]
        return np.concatenate(parts) if parts else np.zeros(0)

    def site_pose(self, site: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and 3×3 rotation of a site (e.g. tcp_left)."""
        s = self.data.site(site)
        return s.xpos.copy(), s.xmat.reshape(3, 3).copy()

    def show(self, qpos: np.ndarray) -> None:
        """Pose the whole scene at `qpos` (another station's, for rendering it): positions only, no physics step."""
        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)

    def render(self, roles: tuple[str, ...] = tuple(CAMERAS)) -> dict[str, np.ndarray]:
        """One (S, S, 3) uint8 image per camera role."""
        if self._renderer is None:
            size = self.config.image_size
            self._renderer = mujoco.Renderer(self.model, size, size)
        out = {}
        for role in roles:
            self._renderer.update_scene(self.data, camera=role, scene_option=self._scene_option)
            out[role] = self._renderer.render().copy()
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
