"""Two Meta-World Sawyer arms on one table, composed with ``mujoco.MjSpec``, driven by mocap.

The scene is built, never copied: Meta-World's own table scene (``scene/basic_scene.xml``) is the
world; its Sawyer (``objects/assets/xyz_base.xml``, the arm every Meta-World task includes, with
the gripper actuators and the mocap weld of its task files) is loaded once per arm and attached
under a frame at the arm's base with the prefix ``left/`` or ``right/``; the task's objects and
goal markers are added from the catalog's data. Each arm is driven exactly as Meta-World drives
its one arm (``SawyerXYZEnv.set_xyz_action``): the action's first three numbers move the arm's
mocap body by ``action * 1/100`` m, clipped to the arm's box, the fourth is the gripper's
position command ``[g, -g]``, and one env step is 5 MuJoCo steps of 2.5 ms.

Reset is cheap: the arms' settled configuration (Meta-World settles the hand for 50 env steps
on every reset) is computed once per scene and restored by copying ``qpos``.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import mujoco
import numpy as np

from vlapro_envs.errors import ArtifactFormatError

from ..predicates import SimView
from .catalog import AGENTS, BimanualTaskSpec, arm_layout, object_types

__all__ = ["BimanualSim", "ArmView", "ACTION_SCALE", "FRAME_SKIP", "MESH_CELL", "WORLD_CAMERAS", "metaworld_assets",
           "build_spec", "cluster_vertices"]

ACTION_SCALE = 1.0 / 100  # Meta-World's SawyerXYZEnv.action_scale
FRAME_SKIP = 5  # Meta-World's frame_skip
_MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0])  # Meta-World's mocap orientation (gripper down)
_WELD_DATA = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])  # reset_mocap_welds
_SETTLE_STEPS = 50  # Meta-World's _reset_hand
WORLD_CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4")
"""The scene's cameras (Meta-World's world cameras, one copy; the arms' own cameras carry a prefix)."""
MESH_CELL = 0.01
"""Metres: cell of the arms' simplified visual meshes. A 224-px frame from the corner cameras
spans about 8 mm per pixel at the arms, so the simplification is about one pixel there: the
arms drop from 133,000 to 26,000 drawn triangles, a 224-px ``corner2`` frame differs from the
full meshes' by under 1/255 per pixel on average, and frames/s triple on a software renderer."""


def metaworld_assets() -> str:
    """The installed Meta-World package's ``assets`` folder."""
    import metaworld

    return os.path.join(os.path.dirname(metaworld.__file__), "assets")


def _arm_xml(assets: str) -> str:
    # Meta-World's arm, as its task files include it (e.g. sawyer_xyz/sawyer_pick_place_v3.xml),
    # without the task: the two gripper actuators and the mocap weld.
    return f"""<mujoco model="sawyer">
 <compiler meshdir="{assets}/sawyer_xyz" texturedir="{assets}/sawyer_xyz"/>
 <include file="{assets}/objects/assets/xyz_base_dependencies.xml"/>
 <worldbody><include file="{assets}/objects/assets/xyz_base.xml"/></worldbody>
 <actuator>
  <position ctrllimited="true" ctrlrange="-1 1" joint="r_close" kp="400" user="1"/>
  <position ctrllimited="true" ctrlrange="-1 1" joint="l_close" kp="400" user="1"/>
 </actuator>
 <equality><weld body1="mocap" body2="hand" solref="0.02 1"/></equality>
</mujoco>"""


def _world_xml(assets: str) -> str:
    return f"""<mujoco model="vlapro-bimanual">
 <compiler angle="radian" inertiafromgeom="auto" inertiagrouprange="4 5"
           meshdir="{assets}/sawyer_xyz" texturedir="{assets}/sawyer_xyz"/>
 <include file="{assets}/scene/basic_scene.xml"/>
</mujoco>"""


def _read_stl(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(n, 3)`` and faces ``(m, 3)`` of a binary STL file (Meta-World's mesh format)."""
    with open(path, "rb") as f:
        raw = f.read()
    n = int.from_bytes(raw[80:84], "little")
    if len(raw) != 84 + 50 * n:
        raise ArtifactFormatError(f"{path} is not a binary STL file: {len(raw)} bytes, a binary STL of {n} triangles has {84 + 50 * n}")
    record = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    tri = np.frombuffer(raw, dtype=record, count=n, offset=84)["v"].reshape(-1, 3).astype(np.float64)
    vert, inv = np.unique(tri, axis=0, return_inverse=True)
    return vert, inv.reshape(n, 3)


def cluster_vertices(vert: np.ndarray, face: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering simplification (Rossignac and Borrel, 1993): vertices in one cubic cell of
    side ``cell`` merge into their mean; faces that collapse, or repeat, are dropped."""
    key = np.floor(vert / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    count = np.bincount(inv)
    merged = np.zeros((len(count), 3))
    np.add.at(merged, inv, vert)
    merged /= count[:, None]
    f = inv[face]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return merged, f[np.sort(first)]


def _light_visual_meshes(arm: mujoco.MjSpec, assets: str) -> None:
    """Draw the arm with simplified copies of its meshes (:data:`MESH_CELL`); collide as before.

    A visual-only geom (``contype = conaffinity = 0``) takes the simplified mesh; a colliding
    mesh geom keeps its mesh and collision, is hidden (group 3), and gets a visual-only twin
    with the simplified mesh. The compiler reads inertia from geom groups 4-5 only, so no body's
    mass or inertia changes: the physics is the same, bit for bit (tested).
    """
    light: dict[str, str] = {}
    for mesh in list(arm.meshes):
        if not mesh.file.lower().endswith(".stl"):
            continue
        vert, face = cluster_vertices(*_read_stl(os.path.join(assets, "sawyer_xyz", mesh.file)), MESH_CELL)
        name = f"{mesh.name}_light"
        arm.add_mesh(name=name, uservert=vert.ravel().tolist(), userface=face.ravel().tolist(), scale=mesh.scale)
        light[mesh.name] = name
    for geom in list(arm.geoms):
        if geom.type != mujoco.mjtGeom.mjGEOM_MESH or geom.meshname not in light or geom.group >= 3:
            continue
        if geom.contype == 0 and geom.conaffinity == 0:
            geom.meshname = light[geom.meshname]
            continue
        twin = geom.parent.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=light[geom.meshname], pos=geom.pos,
                                    quat=geom.quat, rgba=geom.rgba, material=geom.material, group=geom.group,
                                    contype=0, conaffinity=0)
        twin.alt = geom.alt
        geom.group = 3


def build_spec(task: BimanualTaskSpec, *, light_meshes: bool = True) -> mujoco.MjSpec:
    """The task's scene as an ``MjSpec`` (both arms attached, objects and goal markers added).

    ``light_meshes``: draw the arms with simplified meshes (see :func:`_light_visual_meshes`).
    """
    assets = metaworld_assets()
    world = mujoco.MjSpec.from_string(_world_xml(assets))
    layout = arm_layout()
    for side in AGENTS:
        arm = mujoco.MjSpec.from_string(_arm_xml(assets))
        if light_meshes:
            _light_visual_meshes(arm, assets)
        for cam in list(arm.cameras):
            if cam.name in WORLD_CAMERAS:  # scene cameras: keep one world copy, unprefixed
                if side == AGENTS[0]:
                    copy = world.worldbody.add_camera(name=cam.name, pos=cam.pos, quat=cam.quat, fovy=cam.fovy, mode=cam.mode)
                    copy.alt = cam.alt  # euler / xyaxes as written
                cam.delete()
        frame = world.worldbody.add_frame(pos=list(layout[side]["base"]))
        world.attach(arm, frame=frame, prefix=f"{side}/")
    for geom in world.geoms:
        # Meta-World's arm has fully transparent collision shells drawn in group 1; a renderer
        # still sorts and blends them (half the frame time with two arms). Group 3 is not drawn
        # by default and takes no part in inertia (the compiler reads groups 4-5): physics unchanged.
        if geom.rgba[3] == 0 and geom.group < 3:
            geom.group = 3
    types = object_types()
    for o in task.objects:
        t = types[o.type]
        half = [float(s) for s in t["size"]]
        body = world.worldbody.add_body(name=o.name, pos=[0.0, 0.6, half[2]])
        # explicit inertia: the compiler takes inertia from geom groups 4-5 only (Meta-World's rule)
        body.explicitinertial = True
        body.mass = o.mass
        body.ipos = [0.0, 0.0, 0.0]
        body.iquat = [1.0, 0.0, 0.0, 0.0]
        a, b, c = (2 * h for h in half)
        body.inertia = [o.mass / 12 * (b * b + c * c), o.mass / 12 * (a * a + c * c), o.mass / 12 * (a * a + b * b)]
        body.add_freejoint(name=f"{o.name}_joint")
        body.add_geom(
            name=f"{o.name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=half, rgba=list(o.rgba),
            # Meta-World's pick-place object contact parameters
            friction=[1.0, 0.1, 0.002], condim=4, solimp=[0.99, 0.99, 0.01, 0.5, 2.0], solref=[0.01, 1.0],
        )
        for site, offset in t["sites"].items():
            body.add_site(name=f"{o.name}.{site}", pos=list(offset), size=[0.006, 0.006, 0.006], rgba=[1, 1, 1, 0.6])
    for g in task.goals:
        world.worldbody.add_site(name=f"goal:{g.name}", pos=[0, 0.6, 0.02], size=[0.02, 0.02, 0.02], rgba=[0, 0, 0.8, 0.5])
    return world


_MODELS: dict[tuple[str, bool], mujoco.MjModel] = {}
_SETTLED: dict[tuple[str, bool], np.ndarray] = {}  # qpos after the once-run settling (deterministic)


def _compiled(task: BimanualTaskSpec, light_meshes: bool) -> mujoco.MjModel:
    """A fresh copy of the task's compiled model (compiled once per process: about 0.3 s)."""
    key = (task.name, light_meshes)
    if key not in _MODELS:
        _MODELS[key] = build_spec(task, light_meshes=light_meshes).compile()
    return copy.deepcopy(_MODELS[key])


@dataclass
class _Arm:
    mocap: int
    hand: int
    rclaw: int
    lclaw: int
    ctrl: tuple[int, int]
    low: np.ndarray
    high: np.ndarray
    hand_init: np.ndarray


class ArmView(SimView):
    """:class:`~vlapro_envs.predicates.SimView` for one arm of the two-arm scene.

    The suite's predicates run on it unchanged: ``hand`` is this arm's hand, ``obj``/``obj2``/
    ``goal`` are the scene points the task's data names for this arm; contacts count this arm's
    pads and hand against the task's objects only (the other arm is not an object).
    """

    def __init__(self, model: Any, data: Any, prefix: str, object_bodies: list[int]) -> None:  # noqa: D107
        self.env = SimpleNamespace(model=model, data=data)
        root = model.body_rootid
        body_of_geom = model.geom_bodyid
        self._geom_root = root[body_of_geom]
        self._is_object_geom = np.isin(self._geom_root, object_bodies)
        hand_body = model.body(f"{prefix}hand").id
        hand_bodies = {b for b in range(model.nbody) if self._is_descendant(model, b, hand_body)}
        self._is_hand_geom = np.isin(body_of_geom, sorted(hand_bodies))
        self._left_pad = np.zeros(model.ngeom, dtype=bool)
        self._left_pad[model.geom(f"{prefix}leftpad_geom").id] = True
        self._right_pad = np.zeros(model.ngeom, dtype=bool)
        self._right_pad[model.geom(f"{prefix}rightpad_geom").id] = True
        self._joint_cache: dict[str, int] = {}
        self.points: dict[str, np.ndarray] = {}
        self.info: dict[str, Any] = {}
        self._contacts = None
        self._init_q: dict[str, float] = {}

    def update_points(self, hand: np.ndarray, obj: np.ndarray, obj2: np.ndarray, goal: np.ndarray,
                      info: dict[str, Any], *, reset: bool = False) -> None:
        """Fresh points (read, not copied: the caller owns the arrays) and evaluation ``info``."""
        p = self.points
        p["hand"], p["obj"], p["obj2"], p["goal"] = hand, obj, obj2, goal
        if reset:
            p["hand_init"], p["obj_init"], p["obj2_init"] = hand.copy(), obj.copy(), obj2.copy()
            self._init_q = {}
        self.info = info
        self._contacts = None


class BimanualSim:
    """The two-arm MuJoCo scene of one task: reset, step, and the scene points.

    ``points[name]`` is the live world position of every object, object site and goal
    (``task.points()``), refreshed by :meth:`reset` and :meth:`step`.
    """

    def __init__(self, task: BimanualTaskSpec, *, width: int = 224, height: int = 224,
                 light_meshes: bool = True) -> None:  # noqa: D107
        self.task = task
        self.model = _compiled(task, light_meshes)
        m = self.model
        m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), int(width))
        m.vis.global_.offheight = max(int(m.vis.global_.offheight), int(height))
        for i in range(m.neq):
            if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                m.eq_data[i] = _WELD_DATA
        self.data = mujoco.MjData(m)
        layout = arm_layout()
        self.arms: dict[str, _Arm] = {}
        for side in AGENTS:
            pre = f"{side}/"
            act = [m.actuator(i) for i in range(m.nu)]
            ctrl = [a.id for a in act if a.name.startswith(pre) or m.actuator_trnid[a.id, 0] in (
                m.joint(pre + "r_close").id, m.joint(pre + "l_close").id)]
            r = [i for i in ctrl if m.actuator_trnid[i, 0] == m.joint(pre + "r_close").id][0]
            left = [i for i in ctrl if m.actuator_trnid[i, 0] == m.joint(pre + "l_close").id][0]
            self.arms[side] = _Arm(
                mocap=int(m.body_mocapid[m.body(pre + "mocap").id]),
                hand=m.body(pre + "hand").id,
                rclaw=m.body(pre + "rightclaw").id,
                lclaw=m.body(pre + "leftclaw").id,
                ctrl=(r, left),
                low=np.array(layout[side]["mocap_low"]),
                high=np.array(layout[side]["mocap_high"]),
                hand_init=np.array(layout[side]["hand_init"]),
            )
        self._ctrl_r = np.array([self.arms[s].ctrl[0] for s in AGENTS])
        self._ctrl_l = np.array([self.arms[s].ctrl[1] for s in AGENTS])
        self._mocap_ids = np.array([self.arms[s].mocap for s in AGENTS])
        self._mocap_low = np.stack([self.arms[s].low for s in AGENTS])
        self._mocap_high = np.stack([self.arms[s].high for s in AGENTS])
        types = object_types()
        self._obj_body = {o.name: m.body(o.name).id for o in task.objects}
        self._obj_qpos = {o.name: int(m.jnt_qposadr[m.joint(f"{o.name}_joint").id]) for o in task.objects}
        self._obj_half = {o.name: float(types[o.type]["size"][2]) for o in task.objects}
        self._sites = {f"{o.name}.{s}": m.site(f"{o.name}.{s}").id for o in task.objects for s in types[o.type]["sites"]}
        self._goal_site = {g.name: m.site(f"goal:{g.name}").id for g in task.goals}
        self.points: dict[str, np.ndarray] = {p: np.zeros(3) for p in task.points()}
        self._goal_values: dict[str, np.ndarray] = {}
        self.views = {side: ArmView(m, self.data, f"{side}/", list(self._obj_body.values())) for side in AGENTS}
        key = (task.name, light_meshes)
        if key not in _SETTLED:
            _SETTLED[key] = self._settle()
        self._settled_qpos = _SETTLED[key]

    # -- reset ---------------------------------------------------------------------------
    def _settle(self) -> np.ndarray:
        """Meta-World's ``_reset_hand``, run once: both hands held at ``hand_init``, grippers open."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for _ in range(_SETTLE_STEPS):
            for side in AGENTS:
                arm = self.arms[side]
                d.mocap_pos[arm.mocap] = arm.hand_init
                d.mocap_quat[arm.mocap] = _MOCAP_QUAT
            d.ctrl[self._ctrl_r], d.ctrl[self._ctrl_l] = -1.0, 1.0
            mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        return d.qpos.copy()

    def reset(self, rng: np.random.Generator) -> None:
        """Restore the settled arms, draw object starts and goals from ``rng``."""
        m, d = self.model, self.data
        d.qpos[:] = self._settled_qpos
        d.qvel[:] = 0.0
        d.act[:] = 0.0
        d.ctrl[:] = 0.0
        d.time = 0.0
        d.qacc_warmstart[:] = 0.0
        for side in AGENTS:
            arm = self.arms[side]
            d.mocap_pos[arm.mocap] = arm.hand_init
            d.mocap_quat[arm.mocap] = _MOCAP_QUAT
        for o in self.task.objects:
            xy = rng.uniform(o.low, o.high)
            adr = self._obj_qpos[o.name]
            d.qpos[adr:adr + 7] = [xy[0], xy[1], self._obj_half[o.name], 1.0, 0.0, 0.0, 0.0]
        mujoco.mj_kinematics(m, d)
        self._goal_values = {}
        for g in self.task.goals:
            if g.low is not None:
                self._goal_values[g.name] = rng.uniform(g.low, g.high)
            elif g.at_reset:
                self._goal_values[g.name] = self._point_now(g.point) + np.asarray(g.offset)
        mujoco.mj_forward(m, d)
        self._refresh()

    # -- step ----------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> None:
        """``actions``: (2, 4) array, rows in :data:`AGENTS` order, already clipped to [-1, 1]."""
        m, d = self.model, self.data
        ids = self._mocap_ids
        pos = d.mocap_pos[ids] + actions[:, :3] * ACTION_SCALE
        np.clip(pos, self._mocap_low, self._mocap_high, out=pos)
        d.mocap_pos[ids] = pos
        g = actions[:, 3]
        d.ctrl[self._ctrl_r] = g
        d.ctrl[self._ctrl_l] = -g
        mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        mujoco.mj_forward(m, d)  # as Meta-World: positions and contacts of the new state
        self._refresh()

    # -- points --------------------------------------------------------------------------
    def _point_now(self, name: str) -> np.ndarray:
        if name in self._obj_body:
            return self.data.xpos[self._obj_body[name]].copy()
        if name in self._sites:
            return self.data.site_xpos[self._sites[name]].copy()
        return self.points[name].copy()

    def _refresh(self) -> None:
        d, p = self.data, self.points
        for name, bid in self._obj_body.items():
            p[name][:] = d.xpos[bid]
        for name, sid in self._sites.items():
            p[name][:] = d.site_xpos[sid]
        for g in self.task.goals:
            if g.name in self._goal_values:
                p[g.name][:] = self._goal_values[g.name]
            else:
                p[g.name][:] = p[g.point] + g.offset
        for g in self.task.goals:  # the markers show the goals, in this frame
            sid = self._goal_site[g.name]
            self.model.site_pos[sid] = p[g.name]
            # a world-body site's world position is its model position; written now, not at the next
            # mj_forward, so a frame drawn after reset or step shows this episode's goal (the first frame
            # after reset showed the previous episode's marker, so reset(seed=s) twice gave two frames)
            d.site_xpos[sid] = p[g.name]

    def hand(self, side: str) -> np.ndarray:
        return self.data.xpos[self.arms[side].hand]

    def gripper(self, side: str) -> float:
        """Finger opening in [0, 1], as Meta-World's ``obs[3]``."""
        arm = self.arms[side]
        dist = float(np.linalg.norm(self.data.xpos[arm.rclaw] - self.data.xpos[arm.lclaw]))
        return min(max(dist / 0.1, 0.0), 1.0)

    def quat_of(self, point: str) -> np.ndarray:
        """The orientation of the body a point lies on (zeros for a goal)."""
        obj = point.split(".")[0]
        if obj in self._obj_body:
            return self.data.xquat[self._obj_body[obj]]
        return np.zeros(4)
