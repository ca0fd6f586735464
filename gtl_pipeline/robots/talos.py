"""Talos legs: URDF lookup (example-robot-data), reduction to the 12 leg joints, morphology.

The URDF is located through the installed ``example-robot-data`` distribution (a cmeel wheel: its
files live under ``<site-packages>/cmeel.prefix/share/example-robot-data/robots``), never through a
machine path.  Lookup order: ``$EXAMPLE_ROBOT_DATA_MODEL_DIR`` (a ``robots`` folder), the files of the
installed distribution (``importlib.metadata``), then ``cmeel.consts.CMEEL_PREFIX`` and the
``example_robot_data`` Python module of older releases.

Morphology (see docs/walking.md):
- ``thigh_scale`` scales the knee joint placement (hip -> knee translation) and the z component
  (along the leg) of the thigh link COM offset; ``shank_scale`` does the same for the ankle joint
  placement and the shank link.  Link masses and rotational inertias about their COM are kept.
- ``payload_kg`` is a point mass rigidly attached to the pelvis (base) at ``PAYLOAD_OFFSET`` in the
  base frame (on the torso, in the sagittal plane: left/right symmetry is kept).
- ``patient_legs = (height, weight)`` (the coupled patient-exoskeleton model, `patient_morphology`):
  the exoskeleton's thigh and shank links are stretched along the leg by their scale (constant
  density: mass x s, COM z x s, second moments along the leg x s^3, see `stretch_inertia`), and the
  patient's thigh, shank and foot (Winter's tables, `patient_leg_segments`) are rigidly attached to
  the thigh, shank and foot links of both legs.
"""
from __future__ import annotations

import functools
import importlib.metadata
import os
from pathlib import Path

import numpy as np
import pinocchio as pin

URDF_RELPATH = "talos_data/robots/talos_reduced.urdf"
SRDF_RELPATH = "talos_data/srdf/talos.srdf"

LEG_JOINT_NAMES: list[str] = [f"leg_left_{i}_joint" for i in range(1, 7)] + [
    f"leg_right_{i}_joint" for i in range(1, 7)
]
LEFT_SOLE_FRAME = "left_sole_link"
RIGHT_SOLE_FRAME = "right_sole_link"
BASE_JOINT_NAME = "root_joint"

# Flat contact patch of the sole, from the collision mesh ankle_X_collision.stl: the faces within
# 5 mm of its lowest point (z = -0.1074 in the ankle frame, 0.4 mm under the sole frame) span
# x in [-0.111, 0.100], y in [-0.062, 0.062] (sole frame).  We use the centred rectangle
# |x| <= 0.100, |y| <= 0.062 (see sole_patch_from_mesh()).
SOLE_HALF_LENGTH = 0.100
SOLE_HALF_WIDTH = 0.062

GRAVITY = 9.81  # Pinocchio's default (model.gravity = [0, 0, -9.81])

# Knee (thigh) and ankle (shank) joints whose placements are scaled, and the links (bodies of the
# parent joints) whose COM offsets are scaled.
THIGH_SCALED_JOINTS = ("leg_left_4_joint", "leg_right_4_joint")  # placement: hip -> knee
SHANK_SCALED_JOINTS = ("leg_left_5_joint", "leg_right_5_joint")  # placement: knee -> ankle
THIGH_BODIES = ("leg_left_3_joint", "leg_right_3_joint")  # bodies carried by these joints
SHANK_BODIES = ("leg_left_4_joint", "leg_right_4_joint")
FOOT_BODIES = ("leg_left_6_joint", "leg_right_6_joint")  # ankle roll: the foot link (sole frame below it)

PAYLOAD_OFFSET = np.array([0.0, 0.0, 0.20])  # payload COM in the base (pelvis) frame [m]

# Nominal segment lengths of the URDF (knee and ankle joint placements) and fixed leg geometry.
THIGH_LENGTH = 0.38   # m, hip -> knee (leg_*_4_joint placement)
SHANK_LENGTH = 0.325  # m, knee -> ankle (leg_*_5_joint placement)
ANKLE_HEIGHT = 0.107  # m, ankle -> sole frame
HIP_OFFSET = np.array([-0.02, 0.085, -0.27105])  # left hip (leg_left_1_joint) in the base frame

# Patient upper body from anthropometric tables: D. A. Winter, Biomechanics and Motor Control of Human
# Movement (4th ed., 2009), Table 4.1 (segment mass fractions, COM location, radius of gyration) and
# Fig. 4.1 (segment lengths as fractions of the body height H).  HAT = head, arms and trunk,
# segment from the greater trochanter (hip) to the glenohumeral joint, length 0.288 H
# (0.818 H - 0.530 H); mass 0.678 W; COM 0.626 of the segment length from the hip; radius of
# gyration about the COM 0.496 of the segment length (sagittal and frontal axes).  The table has
# no value about the vertical axis: we take 0.25 of the segment length (a trunk cylinder of
# radius ~0.35 L, an assumption stated in docs/walking.md).
WINTER_HAT = {"mass_fraction": 0.678, "length_fraction": 0.288, "com_fraction": 0.626,
              "gyration_transverse": 0.496, "gyration_vertical": 0.25}
# The patient's legs, same source (Table 4.1, per leg): thigh (greater trochanter -> femoral
# condyles) 0.100 W, COM 0.433 of the length from the proximal end, radius of gyration about the COM
# 0.323 L; leg / shank (femoral condyles -> medial malleolus) 0.0465 W, 0.433, 0.302 L; foot
# (lateral malleolus -> head of metatarsal II) 0.0145 W, COM 0.50, 0.475 L.  The segment lengths of
# the thigh and shank are the task's (the exoskeleton is adjusted to the patient).  The foot segment
# runs from the malleolus, 0.039 H above the sole (Fig. 4.1), to the head of metatarsal II on the
# sole, FOOT_REACH = 0.5 of the foot length 0.152 H (Fig. 4.1) ahead of the ankle (an assumption:
# Winter gives the foot length, not this point).  The table has no radius of gyration about the long
# axis of a segment: we take 0.15 L (thigh) and 0.10 L (shank), cylinders of radius 0.21 L and 0.14 L
# (assumed, docs/walking.md); the foot's 0.475 L is used about all three axes (assumed).
WINTER_LEGS = {
    "thigh": {"mass_fraction": 0.100, "com_fraction": 0.433, "gyration_transverse": 0.323, "gyration_axial": 0.15},
    "shank": {"mass_fraction": 0.0465, "com_fraction": 0.433, "gyration_transverse": 0.302, "gyration_axial": 0.10},
    "foot": {"mass_fraction": 0.0145, "com_fraction": 0.50, "gyration": 0.475, "length_fraction": 0.152,
             "ankle_height_fraction": 0.039, "reach_fraction": 0.5},
}


def robots_dir() -> Path:
    """The ``robots`` folder of the installed example-robot-data."""
    candidates: list[Path] = []
    env = os.environ.get("EXAMPLE_ROBOT_DATA_MODEL_DIR")
    if env:
        candidates.append(Path(env))
    try:
        dist = importlib.metadata.distribution("example-robot-data")
        for f in dist.files or ():
            s = str(f)
            if s.endswith(URDF_RELPATH):
                candidates.append(Path(dist.locate_file(f)).parents[2])
                break
        candidates.append(Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    except importlib.metadata.PackageNotFoundError:
        pass
    try:
        from cmeel.consts import CMEEL_PREFIX  # type: ignore

        candidates.append(Path(CMEEL_PREFIX) / "share/example-robot-data/robots")
    except Exception:
        pass
    try:  # older example-robot-data releases ship a Python module
        import example_robot_data  # type: ignore

        candidates.append(Path(example_robot_data.getModelPath(URDF_RELPATH)) / "robots")
    except Exception:
        pass
    for c in candidates:
        if (c / URDF_RELPATH).is_file():
            return c
    raise FileNotFoundError(
        f"{URDF_RELPATH} not found in the installed example-robot-data (tried {candidates})"
    )


def urdf_path() -> Path:
    return robots_dir() / URDF_RELPATH


def srdf_path() -> Path:
    return robots_dir() / SRDF_RELPATH


@functools.lru_cache(maxsize=1)
def _full_model() -> pin.Model:
    model = pin.buildModelFromUrdf(str(urdf_path()), pin.JointModelFreeFlyer())
    pin.loadReferenceConfigurations(model, str(srdf_path()), False)
    return model


@functools.lru_cache(maxsize=1)
def _reduced_base() -> tuple[pin.Model, np.ndarray]:
    full = _full_model()
    q_ref = full.referenceConfigurations["half_sitting"].copy()
    lock = [full.getJointId(n) for n in full.names[2:] if n not in LEG_JOINT_NAMES]
    # Upper body locked at neutral (zero joint angles); its mass is aggregated into the pelvis.
    q_lock = pin.neutral(full)
    red = pin.buildReducedModel(full, lock, q_lock)
    assert list(red.names[2:]) == LEG_JOINT_NAMES, list(red.names)
    q_half = np.array([q_ref[full.joints[full.getJointId(n)].idx_q] for n in LEG_JOINT_NAMES])
    return red, q_half


def half_sitting() -> np.ndarray:
    """The 12 leg joint angles of the SRDF ``half_sitting`` posture (LEG_JOINT_NAMES order)."""
    return _reduced_base()[1].copy()


@functools.lru_cache(maxsize=1)
def pelvis_inertia() -> pin.Inertia:
    """The pelvis link alone (``base_link`` of the full URDF), made exactly left/right symmetric
    (COM y = 0, no xy / yz products), so that the patient model's dynamics are mirror symmetric."""
    I = _full_model().inertias[1]
    c = I.lever.copy()
    c[1] = 0.0
    Ic = I.inertia.copy()
    Ic[0, 1] = Ic[1, 0] = Ic[1, 2] = Ic[2, 1] = 0.0
    return pin.Inertia(float(I.mass), c, Ic)


def upper_body_from_anthropometry(height, weight):
    """Patient HAT (head, arms, trunk) from body height [m] and weight [kg] (Winter's tables).

    Returns ``(mass, com_x, com_z, Ixx, Iyy, Izz)``: COM in the base (pelvis) frame (x over the
    hip axis, z = hip height + 0.626 * 0.288 H) and the principal inertia about the COM.  Plain
    arithmetic: works on floats and on CasADi symbols (the NLP has H and W as parameters).
    """
    w = WINTER_HAT
    L = w["length_fraction"] * height
    m = w["mass_fraction"] * weight
    cz = float(HIP_OFFSET[2]) + w["com_fraction"] * L
    it = m * (w["gyration_transverse"] * L) ** 2
    iz = m * (w["gyration_vertical"] * L) ** 2
    return (m, float(HIP_OFFSET[0]), cz, it, it, iz)


def patient_leg_segments(height, weight, thigh_length, shank_length) -> dict:
    """The patient's thigh, shank and foot of ONE leg (Winter's tables, `WINTER_LEGS`), each as
    ``(mass, c_x, c_z, Ixx, Iyy, Izz)`` in the frame of the exoskeleton link that carries it (thigh:
    the hip pitch link, origin at the hip; shank: the knee link; foot: the ankle roll link, origin at
    the ankle, sole ANKLE_HEIGHT below).  COM at c_y = 0 (on the leg axis: left/right symmetric),
    principal axes along the link axes.  Plain arithmetic: floats or CasADi symbols."""
    out = {}
    for seg, L in (("thigh", thigh_length), ("shank", shank_length)):
        w = WINTER_LEGS[seg]
        m = w["mass_fraction"] * weight
        it, ia = m * (w["gyration_transverse"] * L) ** 2, m * (w["gyration_axial"] * L) ** 2
        out[seg] = (m, 0.0, -w["com_fraction"] * L, it, it, ia)
    w = WINTER_LEGS["foot"]
    reach = w["reach_fraction"] * w["length_fraction"] * height  # ankle -> head of metatarsal II (forward)
    rise = w["ankle_height_fraction"] * height  # malleolus above the sole
    length = (reach ** 2 + rise ** 2) ** 0.5
    m = w["mass_fraction"] * weight
    i = m * (w["gyration"] * length) ** 2
    out["foot"] = (m, w["com_fraction"] * reach, -ANKLE_HEIGHT + (1 - w["com_fraction"]) * rise, i, i, i)
    return out


def stretch_inertia(mass: float, com: np.ndarray, Ic: np.ndarray, s, xp=None):
    """A link of constant density stretched by ``s`` along its z axis (the leg): mass s m, COM
    (c_x, c_y, s c_z), second moments S Sigma S s with S = diag(1, 1, s) (Sigma = tr(Ic)/2 I - Ic, about
    the COM), rotational inertia tr(Sigma') I - Sigma'.  ``s`` may be a CasADi symbol: then ``xp`` is
    casadi and the inertia comes back as an SX matrix."""
    Sig = 0.5 * np.trace(Ic) * np.eye(3) - np.asarray(Ic, float)
    S = [1.0, 1.0, s]
    sig = [[s * S[i] * S[j] * float(Sig[i, j]) for j in range(3)] for i in range(3)]
    tr = sig[0][0] + sig[1][1] + sig[2][2]
    rows = [[(tr if i == j else 0.0) - sig[i][j] for j in range(3)] for i in range(3)]
    c = [float(com[0]), float(com[1]), float(com[2]) * s]
    if xp is None:
        return float(mass) * s, np.array(c, float), np.array(rows, float)
    return float(mass) * s, xp.vertcat(*c), xp.vertcat(*[xp.horzcat(*r) for r in rows])


def patient_morphology(height: float, weight: float, thigh_length: float, shank_length: float) -> dict:
    """Keywords of `load_talos_legs` for a patient in the exoskeleton (the coupled model): robot legs
    scaled to the patient's segments (link masses and inertias stretched with them), the robot's upper
    body replaced by the patient's HAT on the robot's pelvis, the patient's legs on the leg links."""
    ub = tuple(float(x) for x in upper_body_from_anthropometry(float(height), float(weight)))
    return {"thigh_scale": float(thigh_length) / THIGH_LENGTH, "shank_scale": float(shank_length) / SHANK_LENGTH,
            "payload_kg": 0.0, "upper_body": ub, "patient_legs": (float(height), float(weight))}


def apply_morphology(
    model: pin.Model, thigh_scale: float = 1.0, shank_scale: float = 1.0, payload_kg: float = 0.0,
    upper_body: tuple | None = None, patient_legs: tuple | None = None,
) -> pin.Model:
    """Return a copy of the (default-morphology) reduced model with the morphology applied.

    ``upper_body = (mass, com_x, com_z, Ixx, Iyy, Izz)`` replaces the robot's aggregated upper body:
    the base body becomes the (symmetrised) pelvis link plus this body (see
    `upper_body_from_anthropometry`).  ``patient_legs = (height, weight)``: the thigh and shank links
    stretched (`stretch_inertia`) and the patient's leg segments added (`patient_leg_segments`)."""
    m = model.copy()
    if patient_legs is not None:
        H, W = (float(x) for x in patient_legs)
        segs = patient_leg_segments(H, W, THIGH_LENGTH * thigh_scale, SHANK_LENGTH * shank_scale)
        for names, s, seg in ((THIGH_BODIES, thigh_scale, "thigh"), (SHANK_BODIES, shank_scale, "shank"),
                              (FOOT_BODIES, 1.0, "foot")):
            for n in names:
                j = m.getJointId(n)
                I = m.inertias[j]
                if seg != "foot":
                    ms, cs, Is = stretch_inertia(I.mass, I.lever, I.inertia, float(s))
                    I = pin.Inertia(ms, cs, Is)
                pm, cx, cz, ixx, iyy, izz = segs[seg]
                m.inertias[j] = I + pin.Inertia(pm, np.array([cx, 0.0, cz]), np.diag([ixx, iyy, izz]))
    if upper_body is not None:
        mass, cx, cz, ixx, iyy, izz = (float(x) for x in upper_body)
        m.inertias[m.getJointId(BASE_JOINT_NAME)] = pelvis_inertia() + pin.Inertia(
            mass, np.array([cx, 0.0, cz]), np.diag([ixx, iyy, izz]))
    for names, s in ((THIGH_SCALED_JOINTS, thigh_scale), (SHANK_SCALED_JOINTS, shank_scale)):
        for n in names:
            j = m.getJointId(n)
            M = m.jointPlacements[j]
            m.jointPlacements[j] = pin.SE3(M.rotation, M.translation * s)
    for names, s in ((THIGH_BODIES, thigh_scale), (SHANK_BODIES, shank_scale)):
        if patient_legs is not None:
            break  # stretched above
        for n in names:
            j = m.getJointId(n)
            I = m.inertias[j]
            c = I.lever.copy()
            c[2] *= s
            m.inertias[j] = pin.Inertia(I.mass, c, I.inertia)
    if payload_kg != 0.0:
        j = m.getJointId(BASE_JOINT_NAME)
        m.inertias[j] = m.inertias[j] + pin.Inertia(
            float(payload_kg), PAYLOAD_OFFSET.copy(), np.zeros((3, 3))
        )
    return m


def load_talos_legs(thigh_scale: float = 1.0, shank_scale: float = 1.0, payload_kg: float = 0.0,
                    upper_body: tuple | None = None, patient_legs: tuple | None = None) -> pin.Model:
    """Free-flyer Talos reduced to its 12 leg joints (nq 19, nv 18), morphology applied."""
    if not (thigh_scale > 0 and shank_scale > 0 and payload_kg >= 0):
        raise ValueError("thigh_scale, shank_scale must be > 0 and payload_kg >= 0")
    if upper_body is not None and (len(upper_body) != 6 or not float(upper_body[0]) > 0):
        raise ValueError("upper_body must be (mass > 0, com_x, com_z, Ixx, Iyy, Izz)")
    if patient_legs is not None and (len(patient_legs) != 2 or not min(float(x) for x in patient_legs) > 0):
        raise ValueError("patient_legs must be (height > 0, weight > 0)")
    return apply_morphology(_reduced_base()[0], thigh_scale, shank_scale, payload_kg, upper_body, patient_legs)


# Per-joint motor constants K_j [N m / sqrt(W)] at the joint (Joule losses u_j^2 / K_j^2).  The URDF
# gives each joint's effort limit (leg_*_1/6: 100 N m, 2/3/5: 160, 4: 300), not its motor: we assume
# one motor type behind gear ratios that set the peak torques, so K_j is proportional to the
# effort limit (K = n K_motor, tau_max = n tau_motor: the Joule power at the peak torque, tau_max^2 /
# K^2, is the same for every joint).  Normalised to K = 10 N m/sqrt(W) at 160 N m (the earlier
# uniform 0.01 W/(N m)^2 at the hip roll / pitch and ankle pitch): K = 6.25 (100 N m), 18.75 (300).
MOTOR_CONSTANT_REF = (10.0, 160.0)  # (K [N m/sqrt(W)], at this effort limit [N m])


def motor_constants(model: pin.Model | None = None) -> np.ndarray:
    """K_j [N m / sqrt(W)] of the 12 leg joints (LEG_JOINT_NAMES order), from the effort limits."""
    K0, t0 = MOTOR_CONSTANT_REF
    return K0 * joint_limits(model)["tau_max"] / t0


def sole_patch_from_mesh(tol: float = 0.005) -> dict[str, float]:
    """Bounding box (sole frame) of the collision-mesh faces within ``tol`` of the lowest point."""
    import struct

    stl = (robots_dir() / "talos_data/meshes/v2/ankle_X_collision.stl").read_bytes()
    n = struct.unpack("<I", stl[80:84])[0]
    rec = np.frombuffer(stl[84 : 84 + 50 * n], dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    v = rec["v"].reshape(-1, 3).astype(float)
    model = _reduced_base()[0]
    z_sole = model.frames[model.getFrameId(LEFT_SOLE_FRAME)].placement.translation[2]
    low = v[v[:, 2] < v[:, 2].min() + tol]
    return {
        "x_min": low[:, 0].min(), "x_max": low[:, 0].max(),
        "y_min": low[:, 1].min(), "y_max": low[:, 1].max(),
        "z_bottom": v[:, 2].min() - z_sole,
    }


def joint_limits(model: pin.Model | None = None) -> dict[str, np.ndarray]:
    """URDF position / velocity / effort limits of the 12 leg joints (LEG_JOINT_NAMES order)."""
    model = model or _reduced_base()[0]
    return {
        "q_min": model.lowerPositionLimit[7:].copy(),
        "q_max": model.upperPositionLimit[7:].copy(),
        "v_max": model.velocityLimit[6:].copy(),
        "tau_max": model.effortLimit[6:].copy(),
    }
