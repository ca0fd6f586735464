"""The MuJoCo model of the legs, built from the same Pinocchio model the NLP and the validator use.

Why from Pinocchio and not from the URDF file: the task's morphology (patient height, weight,
thigh and shank lengths) changes the model (`robots.talos.load_talos_legs` with the keywords of
`robots.talos.patient_morphology`: scaled joint placements, the patient's upper body on the
pelvis). Walking the Pinocchio tree of that model and writing each joint placement, axis, limit
and link inertia as MJCF gives a simulator whose masses and lengths are the planner's, whatever
the morphology (and whatever a later change to the mass model does to it).

Contact: one box per sole, the problem's flat patch (``SOLE_HALF_LENGTH`` x ``SOLE_HALF_WIDTH``,
its bottom face on the sole frame), against a ground plane; only soles touch the ground (link
capsules are visual). Actuators: one PD servo per leg joint (`controller.JointTracker` sets its gains), its force clipped
at the URDF effort limit.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pinocchio as pin

from gtl_pipeline.robots import talos

AXES = {"RX": "1 0 0", "RY": "0 1 0", "RZ": "0 0 1"}
SOLE_THICKNESS = 0.01  # m, the box's height above the sole plane (collision only)
PATIENT_PARAMS = ("height", "weight", "thigh_length", "shank_length")


def morphology_of(task: Mapping[str, float]) -> dict:
    """Keywords of `talos.load_talos_legs` for a task (the patient parameters of the task space, or the
    morphology scales of the 8-parameter variant)."""
    if all(n in task for n in PATIENT_PARAMS):
        return talos.patient_morphology(*(float(task[n]) for n in PATIENT_PARAMS))
    keys = {"thigh_scale": "thigh_scale", "shank_scale": "shank_scale", "payload_mass": "payload_kg"}
    return {kw: float(task[n]) for n, kw in keys.items() if n in task}


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = pin.Quaternion(R)
    return np.array([q.w, q.x, q.y, q.z])


def _body_link_names(model: pin.Model) -> dict[int, str]:
    """joint id -> the name of the URDF link it carries (its first BODY frame)."""
    out = {}
    for f in model.frames:
        if f.type == pin.FrameType.BODY and f.parentJoint not in out:
            out[f.parentJoint] = f.name
    return out


def mjcf_from_pinocchio(model: pin.Model, *, timestep: float = 1e-3, friction: float = 0.8,
                        name: str = "talos_legs") -> str:
    """MJCF text of a free-flyer Pinocchio model (revolute joints about x, y or z), soles as boxes."""
    links = _body_link_names(model)
    children: dict[int, list[int]] = {}
    for j in range(2, model.njoints):
        children.setdefault(int(model.parents[j]), []).append(j)
    sole_of = {}
    for fname in (talos.LEFT_SOLE_FRAME, talos.RIGHT_SOLE_FRAME):
        f = model.frames[model.getFrameId(fname)]
        sole_of[int(f.parentJoint)] = (fname, f.placement)
    hl, hw, th = talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH, SOLE_THICKNESS

    def inertial(j: int, ind: str) -> str:
        I = model.inertias[j]
        M = I.inertia
        full = [M[0, 0], M[1, 1], M[2, 2], M[0, 1], M[0, 2], M[1, 2]]
        return (f'{ind}<inertial pos="{_fmt(I.lever)}" mass="{float(I.mass):.9g}" '
                f'fullinertia="{_fmt(full)}"/>\n')

    def body(j: int, depth: int) -> str:
        ind = "  " * depth
        M = model.jointPlacements[j]
        s = (f'{ind}<body name="{links.get(j, model.names[j])}" pos="{_fmt(M.translation)}" '
             f'quat="{_fmt(_quat_wxyz(M.rotation))}">\n')
        s += inertial(j, ind + "  ")
        kind = model.joints[j].shortname().replace("JointModel", "")
        if kind not in AXES:
            raise ValueError(f"joint {model.names[j]}: only revolute joints about x, y or z are supported, got {kind}")
        lo, hi = model.lowerPositionLimit[model.joints[j].idx_q], model.upperPositionLimit[model.joints[j].idx_q]
        s += (f'{ind}  <joint name="{model.names[j]}" type="hinge" axis="{AXES[kind]}" '
              f'range="{lo:.9g} {hi:.9g}" limited="true"/>\n')
        for c in children.get(j, []):
            p = model.jointPlacements[c].translation
            if np.linalg.norm(p) > 1e-6:
                s += (f'{ind}  <geom class="visual" type="capsule" size="0.035" '
                      f'fromto="0 0 0 {_fmt(p)}"/>\n')
        if j in sole_of:
            fname, P = sole_of[j]
            centre = P.translation + P.rotation @ np.array([0.0, 0.0, th / 2])
            quat = _fmt(_quat_wxyz(P.rotation))
            s += (f'{ind}  <geom class="visual" type="capsule" size="0.03" fromto="0 0 0 {_fmt(P.translation)}"/>\n'
                  f'{ind}  <geom name="{fname}" class="sole" type="box" size="{hl} {hw} {th / 2}" '
                  f'pos="{_fmt(centre)}" quat="{quat}"/>\n'
                  f'{ind}  <site name="{fname}" pos="{_fmt(P.translation)}" quat="{quat}"/>\n')
        for c in children.get(j, []):
            s += body(c, depth + 1)
        return s + f"{ind}</body>\n"

    root = model.getJointId(talos.BASE_JOINT_NAME)
    base = f'    <body name="{links.get(root, "base_link")}" pos="0 0 1">\n'
    base += '      <freejoint name="root"/>\n' + inertial(root, "      ")
    base += '      <geom class="visual" type="box" size="0.08 0.13 0.06" pos="0 0 -0.2"/>\n'
    base += '      <geom class="visual" type="capsule" size="0.09" fromto="0 0 -0.15 0 0 0.35"/>\n'
    for c in children.get(root, []):
        base += body(c, 3)
    base += "    </body>\n"
    # PD servos with feed-forward: force = kp (ctrl - q) - kd qdot, ctrl = q_ref + (kd v_ref + u_ff) / kp
    # (gains are set by the controller), clipped at the effort limit; the damping is integrated implicitly.
    motors = "".join(
        f'    <general name="{model.names[j]}" joint="{model.names[j]}" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -1 0" '
        f'forcelimited="true" forcerange="{-model.effortLimit[model.joints[j].idx_v]:.9g} '
        f'{model.effortLimit[model.joints[j].idx_v]:.9g}"/>\n'
        for j in range(2, model.njoints))
    return f"""<mujoco model="{name}">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="pyramidal"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="1" rgba="0.55 0.6 0.7 1"/></default>
    <default class="sole"><geom contype="1" conaffinity="2" condim="3" friction="{friction} 0.005 0.0001"
      rgba="0.2 0.2 0.25 1"/></default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".85 .85 .85" rgb2=".7 .7 .7" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" texuniform="true"/>
  </asset>
  <worldbody>
    <light pos="0 -2 4" dir="0 0.4 -1" directional="true"/>
    <geom name="ground" type="plane" size="0 0 0.05" contype="2" conaffinity="1" condim="3"
      friction="{friction} 0.005 0.0001" material="grid"/>
{base}  </worldbody>
  <actuator>
{motors}  </actuator>
</mujoco>
"""


@dataclass
class SimModel:
    """A compiled MuJoCo model of one morphology, with the indices the controller and the metrics read."""

    mj: object  # mujoco.MjModel
    pin_model: pin.Model
    mjcf: str
    qadr: np.ndarray  # qpos address of each leg joint (LEG_JOINT_NAMES order)
    vadr: np.ndarray  # qvel address of each leg joint
    act: np.ndarray  # actuator index of each leg joint
    tau_max: np.ndarray  # effort limits [N m]
    sole_geoms: tuple[int, int]  # (left, right) geom ids
    sole_sites: tuple[int, int]
    ground: int
    mass: float

    @classmethod
    def build(cls, morphology: Mapping | None = None, *, timestep: float = 1e-3, friction: float = 0.8) -> "SimModel":
        """The model of `load_talos_legs(**morphology)` (see `morphology_of`)."""
        import mujoco

        pm = talos.load_talos_legs(**dict(morphology or {}))
        xml = mjcf_from_pinocchio(pm, timestep=timestep, friction=friction)
        mj = mujoco.MjModel.from_xml_string(xml)
        names = talos.LEG_JOINT_NAMES
        qadr = np.array([mj.joint(n).qposadr[0] for n in names])
        vadr = np.array([mj.joint(n).dofadr[0] for n in names])
        act = np.array([mj.actuator(n).id for n in names])
        tau_max = np.array([pm.effortLimit[pm.joints[pm.getJointId(n)].idx_v] for n in names])
        soles = (mj.geom(talos.LEFT_SOLE_FRAME).id, mj.geom(talos.RIGHT_SOLE_FRAME).id)
        sites = (mj.site(talos.LEFT_SOLE_FRAME).id, mj.site(talos.RIGHT_SOLE_FRAME).id)
        mass = float(sum(pm.inertias[i].mass for i in range(pm.njoints)))
        return cls(mj=mj, pin_model=pm, mjcf=xml, qadr=qadr, vadr=vadr, act=act, tau_max=tau_max,
                   sole_geoms=soles, sole_sites=sites, ground=mj.geom("ground").id, mass=mass)


def urdf_from_pinocchio(model: pin.Model, name: str = "talos_legs") -> str:
    """A self-contained URDF of the same tree with primitive geometry (no mesh files to resolve), for
    viewers such as Foxglove's 3D panel: link and joint names are the model's."""
    links = _body_link_names(model)
    root = model.getJointId(talos.BASE_JOINT_NAME)
    hl, hw = talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH
    sole_parent = {}
    for fname in (talos.LEFT_SOLE_FRAME, talos.RIGHT_SOLE_FRAME):
        f = model.frames[model.getFrameId(fname)]
        sole_parent[int(f.parentJoint)] = (fname, f.placement)
    out = [f'<?xml version="1.0"?>\n<robot name="{name}">',
           '  <material name="leg"><color rgba="0.55 0.6 0.7 1"/></material>',
           '  <material name="sole"><color rgba="0.2 0.2 0.25 1"/></material>']

    def link(lname: str, geoms: list[str]) -> str:
        return f'  <link name="{lname}">' + "".join(geoms) + "</link>"

    def cylinder(p: np.ndarray, radius: float) -> str:
        L = float(np.linalg.norm(p))
        if L < 1e-6:
            return ""
        z = p / L
        R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0, 1]), z).toRotationMatrix()
        rpy = pin.rpy.matrixToRpy(R)
        return (f'<visual><origin xyz="{_fmt(p / 2)}" rpy="{_fmt(rpy)}"/><geometry><cylinder radius="{radius}" '
                f'length="{L:.6g}"/></geometry><material name="leg"/></visual>')

    def child_cyls(j):
        return [cylinder(model.jointPlacements[c].translation, 0.035) for c in range(2, model.njoints)
                if model.parents[c] == j]

    out.append(link(links.get(root, "base_link"),
                    ['<visual><origin xyz="0 0 -0.2"/><geometry><box size="0.16 0.26 0.12"/></geometry>'
                     '<material name="leg"/></visual>',
                     '<visual><origin xyz="0 0 0.1"/><geometry><cylinder radius="0.09" length="0.5"/></geometry>'
                     '<material name="leg"/></visual>'] + child_cyls(root)))
    axis = {"RX": "1 0 0", "RY": "0 1 0", "RZ": "0 0 1"}
    for j in range(2, model.njoints):
        geoms = child_cyls(j)
        if j in sole_parent:
            fname, P = sole_parent[j]
            geoms.append(cylinder(P.translation, 0.03))
            c = P.translation + np.array([0, 0, SOLE_THICKNESS / 2])
            geoms.append(f'<visual><origin xyz="{_fmt(c)}"/><geometry><box size="{2 * hl} {2 * hw} '
                         f'{SOLE_THICKNESS}"/></geometry><material name="sole"/></visual>')
        out.append(link(links[j], geoms))
        M = model.jointPlacements[j]
        kind = model.joints[j].shortname().replace("JointModel", "")
        iq, iv = model.joints[j].idx_q, model.joints[j].idx_v
        out.append(
            f'  <joint name="{model.names[j]}" type="revolute"><parent link="{links[int(model.parents[j])]}"/>'
            f'<child link="{links[j]}"/><origin xyz="{_fmt(M.translation)}" rpy="{_fmt(pin.rpy.matrixToRpy(M.rotation))}"/>'
            f'<axis xyz="{axis[kind]}"/><limit lower="{model.lowerPositionLimit[iq]:.6g}" '
            f'upper="{model.upperPositionLimit[iq]:.6g}" effort="{model.effortLimit[iv]:.6g}" '
            f'velocity="{model.velocityLimit[iv]:.6g}"/></joint>')
    for j, (fname, P) in sole_parent.items():
        out.append(f'  <link name="{fname}"/>')
        out.append(f'  <joint name="{fname}_fixed" type="fixed"><parent link="{links[j]}"/><child link="{fname}"/>'
                   f'<origin xyz="{_fmt(P.translation)}" rpy="{_fmt(pin.rpy.matrixToRpy(P.rotation))}"/></joint>')
    out.append("</robot>\n")
    return "\n".join(out)
