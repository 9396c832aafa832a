"""Composer entities of the stacking world: the Fetch arm, the cube blocks and the table arena.

Coordinates follow the gymnasium-robotics Fetch environments (metres, z up): the table top
is at ``TABLE_Z = 0.4``, the table spans x 1.05..1.55, y 0.40..1.10, the (fixed) robot base
stands at ``ROBOT_BASE_POS`` facing +x.  Entities own their MJCF and declare observables;
the task combines them into the observation (``task.py``).
"""

from __future__ import annotations

import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from osil.stacking.world import fetch

# ----------------------------------------------------------------------------- geometry
TABLE_POS = (1.3, 0.75, 0.2)  # centre of the table box (as in the Fetch environments)
TABLE_HALF = (0.25, 0.35, 0.2)
TABLE_Z = TABLE_POS[2] + TABLE_HALF[2]  # 0.4, height of the table top
# Fetch env: base at (0.2869, 0.2641) + initial slide qpos (0.405, 0.48).
ROBOT_BASE_POS = (0.6919, 0.7441, 0.0)

BLOCK_SIZE = 0.05  # edge length (m); 5-6 cm cubes grasp reliably, 4 cm are worse under noise
BLOCK_MASS = 0.2  # kg
# Stiff, well-damped contacts: light blocks with the default solref let the fingers sink in.
BLOCK_SOLREF = (0.004, 1.0)
BLOCK_SOLIMP = (0.95, 0.99, 0.001)
BLOCK_FRICTION = (1.0, 0.005, 0.0001)

# Distinct colours for blocks a..j (tab10 palette).
BLOCK_COLOURS = (
    (0.12, 0.47, 0.71),  # a blue
    (1.00, 0.50, 0.05),  # b orange
    (0.17, 0.63, 0.17),  # c green
    (0.84, 0.15, 0.16),  # d red
    (0.58, 0.40, 0.74),  # e purple
    (0.55, 0.34, 0.29),  # f brown
    (0.89, 0.47, 0.76),  # g pink
    (0.50, 0.50, 0.50),  # h grey
    (0.74, 0.74, 0.13),  # i olive
    (0.09, 0.75, 0.81),  # j cyan
)

# Gripper pointing down (as in Fetch: quaternion (1, 0, 1, 0) normalised).
GRIPPER_QUAT = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)


def _lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> list[float]:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target``."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return [*x, *y]


class TableArena(composer.Arena):
    """Floor, the Fetch table, lights and cameras (``front`` shows all blocks)."""

    def _build(self, name: str = "stacking"):
        super()._build(name=name)
        root = self._mjcf_root
        root.compiler.angle = "radian"
        root.visual.headlight.set_attributes(
            ambient=[0.35, 0.35, 0.35], diffuse=[0.6, 0.6, 0.6], specular=[0.1, 0.1, 0.1]
        )
        root.visual.quality.shadowsize = 2048
        getattr(root.visual, "global").offwidth = 640
        getattr(root.visual, "global").offheight = 480
        root.asset.add(
            "texture", type="skybox", builtin="gradient", rgb1=[0.44, 0.85, 0.56],
            rgb2=[0.46, 0.87, 0.58], width=32, height=32,
        )
        floor_mat = root.asset.add("material", name="floor_mat", rgba=[0.2, 0.2, 0.2, 1])
        table_mat = root.asset.add("material", name="table_mat", rgba=[0.93, 0.93, 0.93, 1])
        # The floor only matters visually: nothing that collides can reach it in normal
        # operation (a block pushed off the table is a manipulation failure either way).
        root.worldbody.add(
            "geom", name="floor", type="plane", pos=[0.8, 0.75, 0], size=[1.2, 1.0, 1],
            material=floor_mat,
        )
        self.table = root.worldbody.add(
            "geom", name="table", type="box", pos=TABLE_POS, size=TABLE_HALF,
            material=table_mat, solref=BLOCK_SOLREF, solimp=BLOCK_SOLIMP,
        )
        root.worldbody.add(
            "light", name="light0", directional="true", pos=[0, 0, 4], dir=[0, 0, -1],
            ambient=[0.2, 0.2, 0.2], diffuse=[0.7, 0.7, 0.7], specular=[0.3, 0.3, 0.3],
            castshadow="false",
        )
        look = (1.28, 0.75, 0.5)
        root.worldbody.add(
            "camera", name="front", pos=[2.05, 0.75, 1.15],
            xyaxes=_lookat_xyaxes((2.05, 0.75, 1.15), look), fovy=45,
        )
        root.worldbody.add(
            "camera", name="top", pos=[1.28, 0.75, 1.9],
            xyaxes=_lookat_xyaxes((1.28, 0.75, 1.9), (1.28, 0.75, 0.4), up=(-1, 0, 0)),
            fovy=35,
        )
        root.worldbody.add(
            "camera", name="side", pos=[1.3, -0.35, 1.0],
            xyaxes=_lookat_xyaxes((1.3, -0.35, 1.0), (1.05, 0.75, 0.55)), fovy=50,
        )


class Block(composer.Entity):
    """A cube block labelled by a letter, with a distinct colour."""

    def _build(self, index: int, size: float = BLOCK_SIZE, mass: float = BLOCK_MASS):
        self.index = index
        self.letter = chr(97 + index)
        self.size = size
        self._mjcf_root = mjcf.RootElement(model=f"block_{self.letter}")
        rgba = [*BLOCK_COLOURS[index % len(BLOCK_COLOURS)], 1.0]
        self.body = self._mjcf_root.worldbody.add("body", name="body")
        self.geom = self.body.add(
            "geom", name="geom", type="box", size=[size / 2] * 3, mass=mass, rgba=rgba,
            condim=4, friction=BLOCK_FRICTION, solref=BLOCK_SOLREF, solimp=BLOCK_SOLIMP,
        )

    @property
    def mjcf_model(self):
        return self._mjcf_root

    def _build_observables(self):
        return BlockObservables(self)


class BlockObservables(composer.Observables):
    """Per-block ``position`` (3,) and ``orientation`` (4,) (disabled by default; the task
    exposes all blocks at once as ``block_pos`` / ``block_quat``)."""

    @composer.observable
    def position(self):
        return observable.MJCFFeature("xpos", self._entity.body)

    @composer.observable
    def orientation(self):
        return observable.MJCFFeature("xquat", self._entity.body)


class FetchArm(composer.Entity):
    """The Fetch arm (7 DOF) with its parallel gripper, base fixed.

    Controlled through a mocap body welded to ``robot0:gripper_link`` (see :meth:`add_mocap`)
    plus the two finger position servos.
    """

    def _build(self):
        self._mjcf_root = fetch.fetch_mjcf()
        find = self._mjcf_root.find
        self.arm_joints = [find("joint", n) for n in fetch.ARM_JOINTS]
        self.finger_joints = [find("joint", n) for n in fetch.FINGER_JOINTS]
        self.finger_actuators = [find("actuator", n) for n in fetch.FINGER_JOINTS]
        self.gripper_body = find("body", fetch.GRIPPER_BODY)
        self.grip_site = find("site", fetch.GRIP_SITE)
        self.finger_geoms = [
            find("geom", "robot0:l_gripper_finger_link"),
            find("geom", "robot0:r_gripper_finger_link"),
        ]
        self.mocap = None

    @property
    def mjcf_model(self):
        return self._mjcf_root

    def add_mocap(self, arena: composer.Arena):
        """Add the mocap body to ``arena`` (mocap bodies must be children of the world) and
        weld it to the gripper link with an identity relative pose, so that the mocap pose
        *is* the target pose of the gripper link (no start offset)."""
        self.mocap = arena.mjcf_model.worldbody.add(
            "body", name="mocap", mocap="true", pos=[1.3, 0.75, 0.6], quat=GRIPPER_QUAT
        )
        self.mocap.add(
            "geom", type="box", size=[0.005] * 3, rgba=[0, 0.5, 0, 0.0], contype=0,
            conaffinity=0, group=5,
        )
        arena.mjcf_model.equality.add(
            "weld", name="mocap_weld", body1=self.mocap, body2=self.gripper_body,
            relpose=[0, 0, 0, 1, 0, 0, 0], solimp=[0.9, 0.95, 0.001], solref=[0.02, 1],
        )
        return self.mocap

    def _build_observables(self):
        return FetchObservables(self)


class FetchObservables(composer.Observables):
    """``grip_pos`` (3,): the grip site between the fingers; ``finger_qpos`` (2,)."""

    @composer.observable
    def grip_pos(self):
        return observable.MJCFFeature("xpos", self._entity.grip_site)

    @composer.observable
    def finger_qpos(self):
        return observable.MJCFFeature("qpos", self._entity.finger_joints)
