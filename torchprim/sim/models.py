"""Robot and scene models in MJCF, written for torchprim (usable by MuJoCo and pytorch-kinematics).

* :func:`arm7_xml`: a 7-DoF torque-controlled arm with the link lengths, joint axes and limits of a
  lightweight collaborative arm of the KUKA LBR iiwa 7 R800 class (public data sheet: 0.34 m to the
  shoulder, 0.40 m upper arm, 0.40 m forearm, 0.126 m wrist to flange, 800 mm reach; limits
  +-170/120/170/120/170/120/175 degrees; joint torques +-176/176/110/110/110/40/40 Nm; ~23 kg),
  primitive geoms, a 6-axis force/torque sensor between the flange and an attachable end-effector
  (``"handle"``, ``"board"``, ``"tray"`` or ``None``).
* :func:`planar_arm_xml`: a planar 2- or 3-link arm in the x-z plane.
* :func:`point_mass_xml`: a 3-D end-effector body on three slide joints, driven by forces.
* :func:`scene_xml`: a world with a floor, optionally a table, a pole, target surfaces, movable
  objects and small parts to sweep, around one of the robots above.

Every model is generated as a string (``compiler angle="radian"``, Euler integrator with implicit
joint damping, 1 kHz by default) so experiments can vary it; :func:`write_model` saves one to disk.
Contact parameters (``solref``, ``solimp``, friction) are set so contact forces are stable at the
control rate (see the tests).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Optional, Sequence, Tuple

__all__ = [
    "ARM7_JOINTS",
    "ARM7_LIMITS",
    "ARM7_TORQUE_LIMITS",
    "arm7_xml",
    "planar_arm_xml",
    "point_mass_xml",
    "scene_xml",
    "write_model",
    "ft_wrench",
    "END_EFFECTORS",
    "plate_end_effector",
]

ARM7_JOINTS = tuple(f"a{i}" for i in range(1, 8))
ARM7_LIMITS = tuple(math.radians(d) for d in (170, 120, 170, 120, 170, 120, 175))
END_EFFECTORS = (None, "handle", "board", "tray")

# (body offset from the previous joint along z, joint axis, link length for the geom, mass kg, radius)
_ARM7 = (  # joints at heights 0.1575, 0.34, 0.54, 0.74, 0.94, 1.14, 1.221; flange at 1.266 m
    (0.1575, "0 0 1", 0.1825, 4.0, 0.07),
    (0.1825, "0 1 0", 0.20, 4.0, 0.065),
    (0.20, "0 0 1", 0.20, 3.0, 0.06),
    (0.20, "0 -1 0", 0.20, 2.7, 0.06),
    (0.20, "0 0 1", 0.20, 1.7, 0.055),
    (0.20, "0 1 0", 0.081, 1.8, 0.05),
    (0.081, "0 0 1", 0.045, 0.3, 0.04),
)
ARM7_TORQUE_LIMITS = (176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0)


def plate_end_effector(offset: float = 0.0, mass: float = 2.0, *, half_size=(0.30, 0.10, 0.01)) -> str:
    """A rigid plate held ``offset`` metres from its centre along its x-axis (paper 000's grate
    grasped at different positions); the ``ee`` site sits on the plate's centre, top face.
    Pass the result as ``end_effector`` to :func:`arm7_xml` / :func:`scene_xml`."""
    hx, hy, hz = (float(v) for v in half_size)
    if not (mass > 0 and min(hx, hy, hz) > 0 and abs(offset) <= hx):
        raise ValueError(f"need mass > 0, positive half sizes and |offset| <= {hx} (the plate's half length); "
                         f"given mass={mass}, half_size={half_size}, offset={offset}")
    return (f'<body name="ee" pos="0 0 0.03"><geom name="plate" class="robot" type="box" size="{hx} {hy} {hz}" '
            f'pos="{-offset} 0 {2 * hz}" mass="{mass}" rgba="0.6 0.6 0.6 1"/><site name="ee" pos="{-offset} 0 {3 * hz}"/></body>')


def _end_effector(kind: Optional[str]) -> str:
    if kind is None:
        return ""
    if isinstance(kind, str) and kind.lstrip().startswith("<body"):  # a custom tool, e.g. plate_end_effector()
        if 'name="ee"' not in kind:
            raise ValueError("a custom end effector must be a <body> with a site named \"ee\"; given one without")
        return kind
    if kind == "handle":  # a vertical grip a human can hold
        return ('<body name="ee" pos="0 0 0.03"><geom name="handle" class="robot" type="cylinder" size="0.02 0.06" pos="0 0 0.06" '
                'mass="0.3" rgba="0.2 0.2 0.2 1"/><site name="ee" pos="0 0 0.06"/></body>')
    if kind == "board":  # a flat board for wiping / sweeping (paper 002)
        return ('<body name="ee" pos="0 0 0.03"><geom name="board" class="robot" type="box" size="0.10 0.02 0.01" pos="0 0 0.02" '
                'mass="0.3" friction="0.6 0.005 0.0001" rgba="0.8 0.7 0.5 1"/><site name="ee" pos="0 0 0.03"/></body>')
    if kind == "tray":  # a gripper-less tray to carry objects
        return ('<body name="ee" pos="0 0 0.03"><geom name="tray" class="robot" type="box" size="0.12 0.12 0.005" pos="0 0 0.005" '
                'mass="0.4" rgba="0.5 0.5 0.6 1"/><site name="ee" pos="0 0 0.01"/></body>')
    raise ValueError(f"end_effector must be one of {END_EFFECTORS} or a custom '<body ...>' snippet; given {kind!r}")


def _arm7_body(end_effector: Optional[str], base_pos: Sequence[float], damping: float, armature: float) -> str:
    xml = f'<body name="base" pos="{base_pos[0]} {base_pos[1]} {base_pos[2]}">'
    xml += '<geom name="base" class="robot" type="cylinder" size="0.09 0.05" pos="0 0 0.05" mass="5" rgba="0.9 0.5 0.1 1"/>'
    closing = "</body>"
    for i, ((off, axis, length, mass, rad), lim) in enumerate(zip(_ARM7, ARM7_LIMITS), start=1):
        xml += (f'<body name="link{i}" pos="0 0 {off}">'
                f'<joint name="a{i}" type="hinge" axis="{axis}" range="{-lim:.6f} {lim:.6f}" damping="{damping}" '
                f'armature="{armature}"/>'
                f'<geom name="link{i}" class="robot" type="capsule" fromto="0 0 0 0 0 {length}" size="{rad}" mass="{mass}" '
                f'rgba="{0.9 if i % 2 else 0.95} {0.5 if i % 2 else 0.95} {0.1 if i % 2 else 0.95} 1"/>')
        closing += "</body>"
    # flange at 0.045 above the last joint's body origin; the F/T sensor body sits between flange and tool
    xml += ('<body name="ft_sensor" pos="0 0 0.045"><geom name="ft_sensor" class="robot" type="cylinder" size="0.035 0.01" '
            'pos="0 0 0.01" mass="0.1" rgba="0.3 0.3 0.3 1"/><site name="flange" pos="0 0 0"/>'
            '<site name="ft" pos="0 0 0.02"/>' + _end_effector(end_effector) + "</body>")
    return xml + closing


_OPTION = ('<compiler angle="radian" autolimits="true"/>'
           '<option timestep="{dt}" gravity="0 0 -9.81" integrator="Euler"/>'
           '<default><geom contype="1" conaffinity="1" solref="0.005 1" solimp="0.95 0.99 0.001" friction="0.8 0.005 0.0001"/>'
           # robot geoms (class "robot") collide with the world but not with each other
           '<default class="robot"><geom contype="2" conaffinity="1"/></default></default>')


def _actuators(joints: Iterable[str], gear: float = 1.0, limits: Optional[Sequence[float]] = None) -> str:
    joints = list(joints)
    lim = [f' ctrlrange="{-l} {l}"' for l in limits] if limits else [""] * len(joints)
    return "<actuator>" + "".join(f'<motor name="{j}" joint="{j}" gear="{gear}"{c}/>' for j, c in zip(joints, lim)) + "</actuator>"


def arm7_xml(end_effector: Optional[str] = "handle", *, base_pos=(0.0, 0.0, 0.0), dt: float = 0.001,
             damping: float = 0.5, armature: float = 0.05, body_only: bool = False) -> str:
    """The 7-DoF arm (torque motors on ``a1..a7``) with an F/T sensor ``ft`` (sensors ``ft_force``,
    ``ft_torque``) and sites ``flange`` / ``ee``.  ``end_effector`` is one of ``END_EFFECTORS`` or a
    custom ``<body>`` snippet holding a site ``ee`` (see :func:`plate_end_effector`).  ``body_only``
    returns just the ``<body>`` for a scene."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0; given {dt}")
    body = _arm7_body(end_effector, base_pos, damping, armature)
    if body_only:
        return body
    return (f'<mujoco model="arm7">{_OPTION.format(dt=dt)}<worldbody><light pos="0 0 3"/>{body}</worldbody>'
            f'{_actuators(ARM7_JOINTS, limits=ARM7_TORQUE_LIMITS)}{_ft_sensors()}</mujoco>')


def _ft_sensors() -> str:
    return '<sensor><force name="ft_force" site="ft"/><torque name="ft_torque" site="ft"/></sensor>'


def planar_arm_xml(n_links: int = 2, *, lengths: Optional[Sequence[float]] = None, base_pos=(0.0, 0.0, 0.5),
                   dt: float = 0.001, damping: float = 0.0) -> str:
    """A planar arm (hinges about y, links along x) with a tip site ``ee``."""
    if n_links not in (2, 3):
        raise ValueError(f"n_links must be 2 or 3; given {n_links}")
    lengths = list(lengths or ([0.4, 0.3] if n_links == 2 else [0.35, 0.3, 0.2]))
    if len(lengths) != n_links or min(lengths) <= 0:
        raise ValueError(f"need {n_links} positive link lengths; given {lengths}")
    xml = f'<body name="link1" pos="{base_pos[0]} {base_pos[1]} {base_pos[2]}">'
    closing = ""
    for i, L in enumerate(lengths, start=1):
        if i > 1:
            xml += f'<body name="link{i}" pos="{lengths[i - 2]} 0 0">'
        xml += (f'<joint name="q{i}" type="hinge" axis="0 1 0" damping="{damping}"/>'
                f'<geom name="link{i}" class="robot" type="capsule" fromto="0 0 0 {L} 0 0" size="0.025" mass="{1.0 / i:.3f}"/>')
        closing += "</body>"
    xml += f'<site name="ee" pos="{lengths[-1]} 0 0"/>' + closing
    return (f'<mujoco model="planar{n_links}">{_OPTION.format(dt=dt)}<worldbody>{xml}</worldbody>'
            f'{_actuators(f"q{i}" for i in range(1, n_links + 1))}</mujoco>')


def point_mass_xml(*, mass: float = 1.0, radius: float = 0.02, start=(0.0, 0.0, 0.3), dt: float = 0.001) -> str:
    """A sphere on x/y/z slide joints (qpos = its centre), force actuators, tip site ``ee`` below it."""
    # one slide joint per body (pytorch-kinematics supports one joint per body); the sphere's
    # centre is qpos (start sets the initial configuration via the joints' ref-free zero)
    tiny = '<inertial pos="0 0 0" mass="1e-4" diaginertia="1e-8 1e-8 1e-8"/>'  # carriers of the slides
    body = ('<body name="slide_x"><joint name="x" type="slide" axis="1 0 0"/>' + tiny +
            '<body name="slide_y"><joint name="y" type="slide" axis="0 1 0"/>' + tiny +
            '<body name="ee_body"><joint name="z" type="slide" axis="0 0 1"/>'
            f'<geom name="tool" class="robot" type="sphere" size="{radius}" mass="{mass}"/><site name="ee" pos="0 0 {-radius}"/>'
            '</body></body></body>')
    return (f'<mujoco model="point_mass">{_OPTION.format(dt=dt)}<worldbody><light pos="0 0 3"/>{body}</worldbody>'
            f'{_actuators("xyz")}</mujoco>')


def scene_xml(robot: str = "arm7", *, end_effector: Optional[str] = "handle", table: bool = True,
              table_pos=(0.6, 0.0, 0.35), table_size=(0.4, 0.5, 0.02), pole: Optional[Tuple[float, float]] = None,
              targets: Sequence[Tuple[str, Sequence[float]]] = (), objects: Sequence[Tuple[str, Sequence[float]]] = (),
              n_parts: int = 0, parts_center=(0.6, 0.0), parts_spread=0.05, parts_size=(0.01, 0.01, 0.01),
              parts_mass: float = 0.02, parts_friction: float = 0.4, table_friction: float = 0.8, rng=None,
              dt: float = 0.001) -> str:
    """A scene around the 7-DoF arm: floor, table, optional pole ``(x, y)``, flat target surfaces
    ``(name, (x, y, z))``, movable boxes ``(name, (x, y, z))`` and ``n_parts`` small boxes
    ``part0..`` (half sizes ``parts_size``) near ``parts_center`` on the table, positions jittered by
    ``parts_spread`` (m, standard deviation) with ``rng``, a ``numpy.random.Generator``, and
    rejected until no two overlap.  Sliding
    friction of a contact is the larger of the two geoms' (MuJoCo's default mixing)."""
    if robot != "arm7":
        raise ValueError(f"scene_xml builds scenes around robot='arm7'; given {robot!r}")
    tx, ty, tz = table_pos
    sx, sy, sz = table_size
    top = tz + sz
    hx, hy, hz = (float(v) for v in parts_size)
    if min(hx, hy, hz) <= 0 or not parts_mass > 0 or not parts_friction > 0 or not table_friction > 0 or parts_spread < 0:
        raise ValueError(f"need positive parts_size, parts_mass, parts_friction, table_friction and parts_spread >= 0; "
                         f"given {parts_size}, {parts_mass}, {parts_friction}, {table_friction}, {parts_spread}")
    world = '<light pos="0 0 3"/><geom name="floor" type="plane" size="3 3 0.1" rgba="0.9 0.9 0.9 1"/>'
    world += _arm7_body(end_effector, (0.0, 0.0, 0.0), 0.5, 0.05)
    if table:
        world += f'<geom name="table" type="box" size="{sx} {sy} {sz}" pos="{tx} {ty} {tz}" friction="{table_friction} 0.005 0.0001" rgba="0.6 0.4 0.3 1"/>'
    if pole is not None:
        world += f'<geom name="pole" type="cylinder" size="0.03 0.3" pos="{pole[0]} {pole[1]} {top + 0.3}" rgba="0.2 0.2 0.8 1"/>'
    for name, (x, y, z) in targets:
        world += f'<geom name="{name}" type="box" size="0.08 0.08 0.005" pos="{x} {y} {z}" rgba="0.2 0.8 0.2 0.6" contype="0" conaffinity="0"/>'
    for name, (x, y, z) in objects:
        world += f'<body name="{name}" pos="{x} {y} {z}"><freejoint name="{name}"/><geom type="box" size="0.05 0.05 0.05" mass="0.5"/></body>'
    if n_parts:
        import numpy as np

        rng = rng if rng is not None else np.random.default_rng(0)
        clearance = 2.0 * math.hypot(hx, hy)  # circumscribed circles apart: no overlap at any yaw
        placed = []
        for k in range(n_parts):
            for _ in range(1000):  # rejection sampling: overlapping parts would be pushed apart explosively
                px = parts_center[0] + parts_spread * rng.standard_normal()
                py = parts_center[1] + parts_spread * rng.standard_normal()
                if all(math.hypot(px - qx, py - qy) > clearance for qx, qy in placed):
                    break
            else:
                raise ValueError(f"cannot place {n_parts} parts of half size {parts_size} without overlap within "
                                 f"parts_spread={parts_spread}; increase the spread or use fewer parts")
            placed.append((px, py))
            world += (f'<body name="part{k}" pos="{px:.4f} {py:.4f} {top + hz + 0.001:.4f}"><freejoint name="part{k}"/>'
                      f'<geom type="box" size="{hx} {hy} {hz}" mass="{parts_mass}" friction="{parts_friction} 0.005 0.0001" '
                      f'rgba="0.9 0.1 0.1 1"/></body>')
    return (f'<mujoco model="scene">{_OPTION.format(dt=dt)}<worldbody>{world}</worldbody>'
            f'{_actuators(ARM7_JOINTS, limits=ARM7_TORQUE_LIMITS)}{_ft_sensors()}</mujoco>')


def ft_wrench(model, data, site: str = "ft") -> "np.ndarray":
    """The wrench the environment applies to the tool, in the world frame, from the F/T sensor.

    MuJoCo's ``force`` / ``torque`` sensors report, in the site frame, the wrench the parent body
    exerts on the child (the sensor body and the tool below it); in static equilibrium that balances
    the external wrench on the tool, so the latter is minus the reading, rotated to the world:
    ``[f (3), t (3)]`` about the sensor site.  The tool's own weight and inertia are
    included in the reading (compensate them, or zero gravity, for a pure contact wrench).
    """
    import mujoco
    import numpy as np

    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise ValueError(f"no site {site!r} in the model")
    fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{site}_force")
    tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{site}_torque")
    if fid < 0 or tid < 0:
        raise ValueError(f"the model has no {site}_force / {site}_torque sensors")
    R = data.site_xmat[sid].reshape(3, 3)
    f = data.sensordata[model.sensor_adr[fid]: model.sensor_adr[fid] + 3]
    t = data.sensordata[model.sensor_adr[tid]: model.sensor_adr[tid] + 3]
    return np.concatenate([-(R @ f), -(R @ t)])


def write_model(xml: str, path) -> Path:
    """Save a generated model atomically (so pytorch-kinematics and MuJoCo can load the same file)."""
    from ..outputs import atomic_write_text

    return atomic_write_text(path, xml)
