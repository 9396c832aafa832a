"""Build the Fetch arm MJCF from the gymnasium-robotics wheel at load time.

The Fetch model (MIT licence, OpenAI / Farama Foundation) ships inside the installed
``gymnasium_robotics`` package as ``envs/assets/fetch/{robot,shared}.xml`` with meshes in
``envs/assets/stls/fetch``.  Nothing is copied into this repository: :func:`fetch_mjcf` reads
those files, rewrites them into one self-contained MJCF document and hands it to
``dm_control.mjcf`` with the mesh files passed as an ``assets`` dict.

What is changed with respect to the original model (and why):

* ``shared.xml``'s materials, meshes, default classes and contact excludes are inlined
  (``mjcf.from_path`` cannot follow the ``<include>`` and the relative asset directories).
* The mocap body and the mocap weld are removed: the mocap body must be a child of the world
  body, so the task puts it into the arena and welds it to ``robot0:gripper_link`` with an
  explicit identity ``relpose`` (see ``entities.FetchArm.add_mocap``).
* The mobile base is fixed (the three slide joints are removed), the torso lift and the
  head joints are removed (they are irrelevant for table-top stacking and cost DOFs).  The
  remaining joints are the 7 arm joints and the 2 finger slide joints.
* Only the gripper link and the two finger pads collide.  The base, torso, head and arm
  links are visual-only (``contype=conaffinity=0``): this drops the base's contacts with the
  floor and the arm's convex-mesh self-collision tests, which were most of the collision
  cost.  With the gripper pointing down, the arm links stay far above the table and blocks.
* The two finger joints are coupled by a joint equality (they move symmetrically).
* Finger actuators: position servos as in Fetch, but with a lower gain and a force limit so
  that the closed fingers squeeze a light block with a bounded force (see ``FINGER_*``).
"""

from __future__ import annotations

import functools
import os
import xml.etree.ElementTree as ET

from dm_control import mjcf

# Finger servo: target position per finger joint in [0, FINGER_RANGE] (m).
FINGER_RANGE = 0.05
FINGER_KP = 3000.0  # N/m (Fetch uses 30000 with a relative command)
FINGER_FORCE = 60.0  # N, force limit per finger
FINGER_PAD_FRICTION = "1.5 0.05 0.01"
# Finger joints: Fetch's armature 100 / damping 1000 close the fingers in ~0.5 s; lighter
# values close them in ~0.15 s, still well damped with FINGER_KP (damping ratio ~0.7).
FINGER_ARMATURE = 10.0
FINGER_DAMPING = 300.0

ARM_JOINTS = (
    "robot0:shoulder_pan_joint",
    "robot0:shoulder_lift_joint",
    "robot0:upperarm_roll_joint",
    "robot0:elbow_flex_joint",
    "robot0:forearm_roll_joint",
    "robot0:wrist_flex_joint",
    "robot0:wrist_roll_joint",
)
FINGER_JOINTS = ("robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint")
GRIPPER_BODY = "robot0:gripper_link"
GRIP_SITE = "robot0:grip"
COLLIDING_BODIES = (
    "robot0:gripper_link",
    "robot0:r_gripper_finger_link",
    "robot0:l_gripper_finger_link",
)
_REMOVED_JOINTS = (
    "robot0:slide0",
    "robot0:slide1",
    "robot0:slide2",
    "robot0:torso_lift_joint",
    "robot0:head_pan_joint",
    "robot0:head_tilt_joint",
)


def assets_dir() -> str:
    """Directory ``gymnasium_robotics/envs/assets`` of the installed wheel."""
    import importlib.util  # locate the wheel without importing it (slow, noisy import)

    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise ImportError(
            "gymnasium-robotics is required: the Fetch MJCF and meshes are read from its wheel"
        )
    path = os.path.join(os.path.dirname(spec.origin), "envs", "assets")
    if not os.path.exists(os.path.join(path, "fetch", "robot.xml")):
        raise FileNotFoundError(f"Fetch assets not found under {path}")
    return path


@functools.lru_cache(maxsize=1)
def _fetch_xml_and_assets() -> tuple[str, tuple[tuple[str, bytes], ...]]:
    root_dir = assets_dir()
    shared = ET.parse(os.path.join(root_dir, "fetch", "shared.xml")).getroot()
    robot = ET.parse(os.path.join(root_dir, "fetch", "robot.xml")).getroot()
    mesh_dir = os.path.join(root_dir, "stls", "fetch")

    out = ET.Element("mujoco", model="fetch")
    ET.SubElement(out, "compiler", angle="radian")

    # --- assets: robot materials and meshes only (textures/skybox belong to the arena) ---
    asset = ET.SubElement(out, "asset")
    assets: dict[str, bytes] = {}
    for el in shared.find("asset"):
        if el.tag == "material" and el.get("name", "").startswith("robot0:"):
            asset.append(el)
        elif el.tag == "mesh":
            fname = el.get("file")
            with open(os.path.join(mesh_dir, fname), "rb") as f:
                assets[fname] = f.read()
            asset.append(el)

    # --- defaults: drop the "robot0:" prefix from class names (mjcf scopes them anyway) ---
    default = shared.find("default")
    out.append(default)

    # --- contact excludes ---
    contact = shared.find("contact")
    out.append(contact)

    # --- worldbody: base_link subtree only (mocap body dropped) ---
    worldbody = ET.SubElement(out, "worldbody")
    base = next(b for b in robot.findall("body") if b.get("name") == "robot0:base_link")
    base.set("pos", "0 0 0")
    for parent in base.iter():
        for child in list(parent):
            if child.tag == "joint" and child.get("name") in _REMOVED_JOINTS:
                parent.remove(child)
    for joint in base.iter("joint"):
        if joint.get("name") in FINGER_JOINTS:
            joint.set("armature", str(FINGER_ARMATURE))
            joint.set("damping", str(FINGER_DAMPING))
    for body in base.iter("body"):
        colliding = body.get("name") in COLLIDING_BODIES
        for geom in body.findall("geom"):
            if not colliding:
                geom.set("contype", "0")
                geom.set("conaffinity", "0")
            elif body.get("name") != GRIPPER_BODY:
                geom.set("friction", FINGER_PAD_FRICTION)
    worldbody.append(base)

    # Couple the fingers (l == r) as in the real Fetch gripper: two independent force-limited
    # servos squeezing a block have a neutral equilibrium, so the block drifts off the
    # gripper centre and is kicked sideways when the fingers open asymmetrically.
    equality = ET.SubElement(out, "equality")
    ET.SubElement(
        equality, "joint", name="finger_coupling", joint1=FINGER_JOINTS[0],
        joint2=FINGER_JOINTS[1], polycoef="0 1 0 0 0", solref="0.01 1",
    )

    actuator = ET.SubElement(out, "actuator")
    for joint in FINGER_JOINTS:
        ET.SubElement(
            actuator,
            "position",
            name=joint,
            joint=joint,
            ctrllimited="true",
            ctrlrange=f"0 {FINGER_RANGE}",
            kp=str(FINGER_KP),
            forcelimited="true",
            forcerange=f"{-FINGER_FORCE} {FINGER_FORCE}",
        )
    xml = ET.tostring(out, encoding="unicode")
    return xml, tuple(sorted(assets.items()))


def fetch_mjcf() -> mjcf.RootElement:
    """A fresh ``mjcf.RootElement`` of the (fixed-base) Fetch arm with its gripper."""
    xml, assets = _fetch_xml_and_assets()
    return mjcf.from_xml_string(xml, assets=dict(assets))
