"""Forward kinematics, Jacobians and damped-least-squares IK through pytorch-kinematics.

One MJCF (or URDF) file serves MuJoCo and pytorch-kinematics alike: :meth:`Kinematics.from_mjcf`
builds a serial chain from it up to a named body or *site* (sites are not frames in
pytorch-kinematics, so a site becomes a fixed tool offset on its body).  All methods are batched
over leading dims and differentiable.

pytorch-kinematics 0.10 with mujoco >= 3.12: ``build_chain_from_mjcf`` looks joint types up in a
table keyed by mujoco enum members, and MuJoCo hands it numpy integers, which fail the lookup
(``KeyError``).  :func:`_patch_joint_type_map` adds plain-``int`` keys once, here, before any chain
is built.  Free joints are not supported by pytorch-kinematics: give it the arm's tree only.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from ._checks import FLOAT_DTYPES, as_real, check_finite, check_flag, describe, positive_int, real_number, validating

__all__ = ["Kinematics", "IKResult", "rotation_error"]

_PATCHED = False


def _patch_joint_type_map() -> None:
    """Make pytorch-kinematics' MJCF joint-type table accept plain integers (see the module docstring)."""
    global _PATCHED
    if _PATCHED:
        return
    import pytorch_kinematics.mjcf as pk_mjcf

    table = pk_mjcf.JOINT_TYPE_MAP
    pk_mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in table.items()}  # int keys match numpy ints and the enums
    _PATCHED = True


class IKResult(NamedTuple):
    """``q (..., n)``, ``converged (...)``, ``error (...)`` (final task-error norm: position, plus the
    weighted orientation error when a rotation was asked for), ``iterations``."""

    q: Tensor
    converged: Tensor
    error: Tensor
    iterations: int


class _default_dtype:
    """Build pytorch-kinematics chains with a float64 default dtype.  (Its URDF parser still
    hard-codes float32 for origins, so URDF chains carry ~3e-8 m of rounding; MJCF chains are
    rebuilt exactly by :func:`_exact_offsets`.)"""

    def __init__(self, dtype):
        self.dtype = dtype

    def __enter__(self):
        self.old = torch.get_default_dtype()
        torch.set_default_dtype(self.dtype)

    def __exit__(self, *exc):
        torch.set_default_dtype(self.old)


def _homogeneous(R=None, p=None) -> Tensor:
    T = torch.eye(4, dtype=torch.float64)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = torch.as_tensor(p, dtype=torch.float64)
    return T


def _axis_angle(axis, angle: float) -> Tensor:
    a = torch.as_tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    K = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _exact_offsets(frame, model, pre: Optional[Tensor] = None, post: Optional[dict] = None) -> dict:
    """Rebuild the chain's transforms from the compiled MuJoCo model, exactly and in float64.

    pytorch-kinematics builds MJCF transforms in float32 and composes ``body . T(p) . R(q)``.
    MuJoCo's joint at ``pos = p`` with reference ``ref`` is ``body . T(p) . R(axis, q - ref) . T(-p)``
    (a slide joint ``T((q - ref) axis)``), so the joint offset here is ``T(p) R(axis, -ref)``
    (``T(p - ref axis)``) and the trailing ``T(-p)`` is folded into the children's link offsets
    (``pre``) and, for the end body, into its tool offset (returned in ``post[name]``).
    """
    import mujoco
    import pytorch_kinematics.transforms as tf

    post = {} if post is None else post
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, frame.name)
    child_pre = None
    if bid >= 0 and frame.link is not None:
        q = model.body_quat[bid].copy()
        Rb = torch.zeros(9, dtype=torch.float64)
        mujoco.mju_quat2Mat(Rb.numpy(), q)
        L = _homogeneous(Rb.reshape(3, 3), model.body_pos[bid].copy())
        if pre is not None:
            L = pre @ L
        frame.link.offset = tf.Transform3d(matrix=L.unsqueeze(0), dtype=torch.float64)
        if model.body_jntnum[bid] == 1:
            j = int(model.body_jntadr[bid])
            p = torch.as_tensor(model.jnt_pos[j].copy(), dtype=torch.float64)
            axis = torch.as_tensor(model.jnt_axis[j].copy(), dtype=torch.float64)
            ref = float(model.qpos0[model.jnt_qposadr[j]])
            if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE):
                J = _homogeneous(_axis_angle(axis, -ref), p)
            else:
                J = _homogeneous(None, p - ref * axis)
            frame.joint.offset = tf.Transform3d(matrix=J.unsqueeze(0), dtype=torch.float64)
            frame.joint.axis = axis
            child_pre = _homogeneous(None, -p)
            post[frame.name] = -p
    for child in frame.children:
        _exact_offsets(child, model, child_pre, post)
    return post


def _without_sites(xml: str, keep=()) -> str:
    """The MJCF for pytorch-kinematics: no ``<site>`` (nor the ``<sensor>`` blocks that refer to
    sites), and no bodies with free / ball joints off the chain (objects and parts of a scene)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    for parent in root.iter():
        for child in [c for c in parent if c.tag in ("site", "sensor", "actuator", "tendon", "equality", "contact")]:
            parent.remove(child)
    for parent in list(root.iter()):
        for child in [c for c in parent if c.tag == "body" and c.get("name") not in keep]:
            joints = [j for j in child if j.tag == "freejoint" or (j.tag == "joint" and j.get("type") in ("free", "ball"))]
            if joints:
                parent.remove(child)
    return ET.tostring(root, encoding="unicode")


def _chain_dtype(dtype) -> torch.dtype:
    if not isinstance(dtype, torch.dtype) or dtype not in FLOAT_DTYPES:
        raise TypeError(f"dtype must be torch.float32 or torch.float64; given "
                        f"{dtype if isinstance(dtype, torch.dtype) else describe(dtype)}")
    return dtype


def _name(x, name: str, allow_none: bool = False) -> Optional[str]:
    if x is None and allow_none:
        return None
    if not isinstance(x, str):
        raise TypeError(f"{name} must be a str (a body / site / link name); given {describe(x)}")
    return x


def _read(source: Union[str, os.PathLike]) -> Tuple[str, Optional[Path]]:
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"source must be a path (str / os.PathLike) or an XML string; given {describe(source)}")
    s = str(source)
    if s.lstrip().startswith("<"):
        return s, None
    p = Path(s)
    if not p.is_file():
        raise ValueError(f"no such model file: {p} (pass a path or an XML string)")
    return p.read_text(), p


def rotation_error(R_target: Tensor, R: Tensor) -> Tensor:
    """Rotation vector (axis * angle, base frame) of ``R_target R^T``: ``(..., 3, 3) x2 -> (..., 3)``.

    The orientation error that IK drives to zero; ``angle / (2 sin angle) vee(E - E^T)`` with its
    series near 0 and the eigen-axis near ``pi`` (where ``vee`` vanishes).  Batch dims broadcast;
    ``R`` takes ``R_target``'s dtype.

    Raises:
        TypeError: non-numeric, complex or half-precision input.
        ValueError: not ``(..., 3, 3)``, NaN / inf, batch dims that do not broadcast.
    """
    R_target = as_real(R_target, "R_target")
    R = as_real(R, "R", like=R_target)
    for name, M in (("R_target", R_target), ("R", R)):
        if M.dim() < 2 or M.shape[-2:] != (3, 3):
            raise ValueError(f"{name} must be (..., 3, 3) rotation matrices; given {tuple(M.shape)}")
        check_finite(M, name)
    try:
        torch.broadcast_shapes(R_target.shape[:-2], R.shape[:-2])
    except RuntimeError:
        raise ValueError(f"batch dims of R_target {tuple(R_target.shape[:-2])} and R {tuple(R.shape[:-2])} do not broadcast") from None
    return _rotation_error(R_target, R)


def _rotation_error(R_target: Tensor, R: Tensor) -> Tensor:
    """:func:`rotation_error` on checked inputs (the IK loop calls it every iteration)."""
    E = R_target @ R.transpose(-1, -2)  # (..., 3, 3)
    v = torch.stack([E[..., 2, 1] - E[..., 1, 2], E[..., 0, 2] - E[..., 2, 0], E[..., 1, 0] - E[..., 0, 1]], -1)
    cos = ((E.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    angle = torch.acos(cos)  # (...,)
    sin = torch.sin(angle)
    small = angle < 1e-6
    scale = torch.where(small, 0.5 + angle**2 / 12.0, angle / (2.0 * torch.where(small, torch.ones_like(sin), sin)))
    out = scale.unsqueeze(-1) * v
    near_pi = angle > math.pi - 1e-4  # vee(E - E^T) ~ 2 sin(angle) a is tiny: take the axis from E + E^T
    # with validation off branch-free (always computed, selected by where): no host read of the angle
    if not validating() or bool(near_pi.any()):
        # (E + E^T) / 2 = cos I + (1 - cos) a a^T: its best-conditioned column is a multiple of a
        B = (E + E.transpose(-1, -2)) / 2.0 - cos[..., None, None] * torch.eye(3, dtype=E.dtype, device=E.device)
        col = B.diagonal(dim1=-2, dim2=-1).argmax(-1)  # (...,)
        axis = torch.gather(B, -1, col[..., None, None].expand(B.shape[:-1] + (1,))).squeeze(-1)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        # the column fixes a only up to sign; vee(E - E^T) = 2 sin(angle) a still carries it (at
        # exactly pi both signs are the same rotation)
        sign = torch.where((axis * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(E.dtype)
        out = torch.where(near_pi.unsqueeze(-1), angle.unsqueeze(-1) * sign * axis, out)
    return out


class Kinematics:
    """A serial kinematic chain (pytorch-kinematics) from the base to an end body or site.

    Build with :meth:`from_mjcf` / :meth:`from_urdf`.  Attributes: ``joint_names``, ``n_joints``,
    ``lower`` / ``upper`` joint limits ``(n,)``.
    """

    def __init__(self, chain, tool_offset: Optional[Tensor] = None, tool_rot: Optional[Tensor] = None,
                 dtype: torch.dtype = torch.float64, device=None) -> None:
        dtype = _chain_dtype(dtype)
        self.chain = chain.to(dtype=dtype, device=device)
        self.dtype, self.device = dtype, device
        self.joint_names = list(self.chain.get_joint_parameter_names())
        self.n_joints = len(self.joint_names)
        lo, hi = self.chain.get_joint_limits()
        self.lower = torch.as_tensor(lo, dtype=dtype, device=device)
        self.upper = torch.as_tensor(hi, dtype=dtype, device=device)
        self.tool_offset = (torch.zeros(3, dtype=dtype, device=device) if tool_offset is None
                            else torch.as_tensor(tool_offset, dtype=dtype, device=device))
        self.tool_rot = (torch.eye(3, dtype=dtype, device=device) if tool_rot is None
                         else torch.as_tensor(tool_rot, dtype=dtype, device=device))

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_mjcf(cls, source, end: str, root: Optional[str] = None, dtype: torch.dtype = torch.float64,
                  device=None) -> "Kinematics":
        """Chain from an MJCF file or string to body or site ``end``.

        A site ``end`` is expressed as a fixed offset (position and orientation) on its parent body;
        MuJoCo's own ``site_xpos`` / ``site_xmat`` are then reproduced (tested).
        """
        import mujoco
        import pytorch_kinematics as pk

        end, root, dtype = _name(end, "end"), _name(root, "root", allow_none=True), _chain_dtype(dtype)
        _patch_joint_type_map()
        xml, path = _read(source)
        try:
            model = mujoco.MjModel.from_xml_path(str(path)) if path is not None else mujoco.MjModel.from_xml_string(xml)
        except Exception as e:  # mujoco raises its own error type for malformed models
            raise ValueError(f"MuJoCo could not load the model: {e}") from None
        body, offset, rot = end, None, None
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, end)
        if sid >= 0:
            body = model.body(int(model.site_bodyid[sid])).name
            offset = torch.as_tensor(model.site_pos[sid].copy())
            q = model.site_quat[sid].copy()
            R = torch.zeros(9, dtype=torch.float64)
            mujoco.mju_quat2Mat(R.numpy(), q)
            rot = R.reshape(3, 3)
        elif mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, end) < 0:
            names = [model.body(i).name for i in range(model.nbody)] + [model.site(i).name for i in range(model.nsite)]
            raise ValueError(f"unknown end {end!r}; bodies and sites: {names}")
        chain_bodies = set()
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        while b > 0:
            chain_bodies.add(model.body(b).name)
            b = int(model.body_parentid[b])
        supported = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        for j in range(model.njnt):
            jb = model.body(int(model.jnt_bodyid[j])).name
            if jb in chain_bodies and int(model.jnt_type[j]) not in supported:
                raise ValueError(f"joint {model.joint(j).name!r} on the chain is not a hinge or slide (pytorch-kinematics "
                                 f"supports those only; free / ball joints cannot be part of the arm)")
        # pytorch-kinematics turns sites into frames and looks frames up by name, so a site named
        # like a body corrupts the chain: hand it the bodies only (sites become tool offsets here)
        xml_bodies = _without_sites(xml, keep=chain_bodies)
        with _default_dtype(torch.float64):
            if path is not None:  # resolve includes / assets relative to the file
                cwd = os.getcwd()
                try:
                    os.chdir(path.parent)
                    full = pk.build_chain_from_mjcf(xml_bodies)
                finally:
                    os.chdir(cwd)
            else:
                full = pk.build_chain_from_mjcf(xml_bodies)
            full = full.to(dtype=torch.float64)
            post = _exact_offsets(full._root, model)
            serial = pk.SerialChain(full, body, root or "", dtype=torch.float64)
        shift = post.get(body)  # the end body's own joint-position correction
        if shift is not None:
            offset = shift if offset is None else offset + shift
        return cls(serial, offset, rot, dtype=dtype, device=device)

    @classmethod
    def from_urdf(cls, source, end: str, root: Optional[str] = None, dtype: torch.dtype = torch.float64,
                  device=None) -> "Kinematics":
        """Chain from a URDF file or string to link ``end``."""
        import pytorch_kinematics as pk

        end, root, dtype = _name(end, "end"), _name(root, "root", allow_none=True), _chain_dtype(dtype)
        xml, _ = _read(source)
        try:
            with _default_dtype(torch.float64):
                chain = pk.build_serial_chain_from_urdf(xml, end, root or "")
        except Exception as e:
            raise ValueError(f"could not build a chain to {end!r} from the URDF: {e}") from None
        return cls(chain, dtype=dtype, device=device)

    # ------------------------------------------------------------------ evaluation

    def _q(self, q, name: str = "q") -> Tuple[Tensor, torch.Size]:
        q = as_real(q, name, dtype=self.dtype)
        if self.device is not None:
            q = q.to(self.device)
        if q.dim() < 1 or q.shape[-1] != self.n_joints:
            raise ValueError(f"{name} must be (..., {self.n_joints}) for joints {self.joint_names}; given {tuple(q.shape)}")
        if validating() and not bool(torch.isfinite(q).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return q.reshape(-1, self.n_joints), q.shape[:-1]

    def fk(self, q: Tensor) -> Tensor:
        """Pose of the end (body or site) in the base frame: ``(..., n) -> (..., 4, 4)``.

        Raises:
            TypeError: non-numeric, complex or half-precision ``q``.
            ValueError: not ``(..., n)``, NaN / inf.
        """
        qf, batch = self._q(q)
        return self._fk(qf).reshape(batch + (4, 4))

    def _fk(self, qf: Tensor) -> Tensor:
        """:meth:`fk` of checked, flat ``q (B, n)`` -> ``(B, 4, 4)``."""
        T = self.chain.forward_kinematics(qf).get_matrix()  # (B, 4, 4) of the end body
        R, p = T[:, :3, :3], T[:, :3, 3]
        pos = p + (R @ self.tool_offset.unsqueeze(-1)).squeeze(-1)  # site offset on the body
        rot = R @ self.tool_rot
        out = torch.zeros(T.shape, dtype=T.dtype, device=T.device)
        out[:, :3, :3] = rot
        out[:, :3, 3] = pos
        out[:, 3, 3] = 1.0
        return out

    def position(self, q: Tensor) -> Tensor:
        """End position ``(..., 3)``."""
        return self.fk(q)[..., :3, 3]

    def jacobian(self, q: Tensor) -> Tensor:
        """Geometric Jacobian ``(..., 6, n)`` (linear rows first) of the end point in the base frame."""
        qf, batch = self._q(q)
        return self._jacobian(qf).reshape(batch + (6, self.n_joints))

    def _jacobian(self, qf: Tensor) -> Tensor:
        """:meth:`jacobian` of checked, flat ``q (B, n)`` -> ``(B, 6, n)``."""
        if qf.shape[0] == 0:  # pytorch-kinematics cannot stack an empty batch
            return qf.new_zeros((0, 6, self.n_joints))
        return self.chain.jacobian(qf, locations=self.tool_offset.expand(qf.shape[0], 3))  # (B, 6, n)

    def ik(self, target: Tensor, q0: Optional[Tensor] = None, *, rotation: Optional[Tensor] = None,
           rot_weight: float = 0.1, max_iter: int = 200, tol: float = 1e-6,
           damping: float = 1e-2, step: float = 1.0, respect_limits: bool = True) -> IKResult:
        """Damped-least-squares IK, batched: ``dq = J^T (J J^T + lambda^2 I)^-1 e`` (Cholesky).

        Args:
            target: end positions ``(..., 3)``.
            q0: initial configurations ``(..., n)`` (default the middle of the joint range / zeros).
            rotation: optional end orientations ``(..., 3, 3)`` (rotation matrices in the base frame);
                without it the IK is position-only and the orientation is free.
            rot_weight: metres per radian weighting the orientation error against the position error
                (``0.1``: one radian counts like 10 cm).
            damping: ``lambda`` (metres): trades accuracy near singularities for bounded steps.

            max_iter: iterations (an int >= 1); tol: convergence threshold on the task error (> 0);
            step: step length (> 0) along the damped Newton direction.

        Returns:
            :class:`IKResult`; ``error`` is ``sqrt(|e_p|^2 + (rot_weight |e_r|)^2)`` with ``e_r`` the
            rotation vector of ``R_target R^T``; unreachable targets come back with ``converged = False``.

        Raises:
            TypeError: non-numeric / complex / half-precision tensors, numbers that are not numbers.
            ValueError: shapes, NaN / inf, non-positive ``rot_weight`` / ``tol`` / ``damping`` /
                ``step``, ``max_iter < 1``, improper rotations, a singular damped system, or an
                iteration that diverges (the value checks -- NaN / inf, rotations, singular, diverged
                -- only with validation on).  The iteration itself stops on the host once every
                target has converged.
        """
        target = as_real(target, "target", dtype=self.dtype)
        if self.device is not None:
            target = target.to(self.device)
        if target.dim() < 1 or target.shape[-1] != 3 or (validating() and not bool(torch.isfinite(target).all())):
            raise ValueError(f"target must be finite (..., 3); given {tuple(target.shape)}")
        rot_weight = real_number(rot_weight, "rot_weight", positive=True)
        max_iter = positive_int(max_iter, "max_iter")
        tol = real_number(tol, "tol", positive=True)
        # lambda > 0: J J^T + lambda^2 I must stay positive definite at singular configurations
        damping = real_number(damping, "damping", positive=True)
        step = real_number(step, "step", positive=True)
        respect_limits = check_flag(respect_limits, "respect_limits")
        if rotation is not None:
            rotation = as_real(rotation, "rotation", dtype=self.dtype)
            if self.device is not None:
                rotation = rotation.to(self.device)
            if rotation.dim() < 2 or rotation.shape[-2:] != (3, 3) or (validating() and not bool(torch.isfinite(rotation).all())):
                raise ValueError(f"rotation must be finite (..., 3, 3); given {tuple(rotation.shape)}")
            eye3 = torch.eye(3, dtype=self.dtype, device=self.device)
            if validating() and (float((rotation @ rotation.transpose(-1, -2) - eye3).abs().max()) > 1e-6
                                 or bool((torch.linalg.det(rotation) < 0).any())):
                raise ValueError("rotation must hold proper rotation matrices (R R^T = I, det R = +1)")
        if q0 is None:
            finite = torch.isfinite(self.lower) & torch.isfinite(self.upper) & (self.upper > self.lower)
            mid = torch.where(finite, 0.5 * (self.lower + self.upper), torch.zeros_like(self.lower))
            q0 = mid.expand(target.shape[:-1] + (self.n_joints,))
        q = as_real(q0, "q0", dtype=self.dtype)
        if self.device is not None:
            q = q.to(self.device)
        if q.dim() < 1 or q.shape[-1] != self.n_joints:
            raise ValueError(f"q0 must be (..., {self.n_joints}) for joints {self.joint_names}; given {tuple(q.shape)}")
        shapes = [q.shape[:-1] if q.dim() else torch.Size(), target.shape[:-1]]
        if rotation is not None:
            shapes.append(rotation.shape[:-2])
        try:
            bshape = torch.broadcast_shapes(*shapes)
        except RuntimeError:
            raise ValueError(f"batch dims of q0 {tuple(shapes[0])}, target {tuple(shapes[1])}"
                             + (f" and rotation {tuple(shapes[2])}" if rotation is not None else "") + " do not broadcast") from None
        q = q.expand(bshape + q.shape[-1:]).clone() if q.dim() else q
        q, batch = self._q(q, "q0")
        tgt = target.expand(batch + (3,)).reshape(-1, 3)
        rot = None if rotation is None else rotation.expand(batch + (3, 3)).reshape(-1, 3, 3)
        m = 3 if rot is None else 6
        eye = torch.eye(m, dtype=self.dtype, device=self.device)
        lim = torch.isfinite(self.lower) & torch.isfinite(self.upper) & (self.upper > self.lower)

        def residual(qq):  # (B, m) task error, orientation rows scaled to metres
            T = self._fk(qq)
            e = tgt - T[:, :3, 3]
            if rot is None:
                return e
            return torch.cat([e, rot_weight * _rotation_error(rot, T[:, :3, :3])], -1)

        it = 0
        for it in range(1, max_iter + 1):
            e = residual(q)  # (B, m)
            if bool((e.norm(dim=-1) < tol).all()):
                break
            J = self._jacobian(q)[:, :m]  # (B, m, n): linear rows, then angular rows (world frame)
            if rot is not None:
                J = torch.cat([J[:, :3], rot_weight * J[:, 3:]], 1)
            A = J @ J.transpose(-1, -2) + damping**2 * eye
            L, info = torch.linalg.cholesky_ex(A)
            if validating() and bool((info > 0).any()):  # lambda^2 below the resolution of J J^T at a singularity
                raise ValueError(f"IK: J J^T + damping^2 I is singular for {int((info > 0).sum())} target(s) (damping = "
                                 f"{damping:g} is below the resolution of J J^T); increase damping")
            dq = (J.transpose(-1, -2) @ torch.cholesky_solve(e.unsqueeze(-1), L)).squeeze(-1)
            q = q + step * dq
            if respect_limits:
                q = torch.where(lim, torch.minimum(torch.maximum(q, self.lower), self.upper), q)
        err = residual(q).norm(dim=-1)
        if validating() and not bool(torch.isfinite(err).all()):
            raise ValueError(f"IK diverged to non-finite joint values for {int((~torch.isfinite(err)).sum())} target(s); "
                             f"reduce step ({step:g}) or increase damping ({damping:g})")
        return IKResult(q.reshape(batch + (self.n_joints,)), (err < tol).reshape(batch), err.reshape(batch), it)

    def ik_trajectory(self, targets: Tensor, q0: Tensor, **kwargs) -> IKResult:
        """IK along paths ``(..., T, 3)``: each step warm-starts from the previous solution (batched
        over the leading dims), which keeps a consistent branch (elbow up / down) along a demo.

        Returns an :class:`IKResult` with ``q (..., T, n)``, ``converged`` / ``error`` ``(..., T)``.
        """
        targets = as_real(targets, "targets", dtype=self.dtype)
        if self.device is not None:
            targets = targets.to(self.device)
        if targets.dim() < 2 or targets.shape[-1] != 3 or targets.shape[-2] < 1:
            raise ValueError(f"targets must be (..., T, 3) with T >= 1; given {tuple(targets.shape)}")
        check_finite(targets, "targets")
        q = as_real(q0, "q0", dtype=self.dtype)
        if self.device is not None:
            q = q.to(self.device)
        if q.dim() < 1 or q.shape[-1] != self.n_joints:
            raise ValueError(f"q0 must be (..., {self.n_joints}); given {tuple(q.shape)}")
        try:
            q = q.expand(targets.shape[:-2] + (self.n_joints,))
        except RuntimeError:
            raise ValueError(f"q0 batch dims {tuple(q.shape[:-1])} do not broadcast against {tuple(targets.shape[:-2])}") from None
        rotation = kwargs.pop("rotation", None)
        if rotation is not None:
            rotation = as_real(rotation, "rotation", dtype=self.dtype)
            if self.device is not None:
                rotation = rotation.to(self.device)
            if rotation.dim() < 2 or rotation.shape[-2:] != (3, 3):
                raise ValueError(f"rotation must be (3, 3) or (..., T, 3, 3); given {tuple(rotation.shape)}")
            if rotation.dim() == 2:  # one orientation for the whole path
                rotation = rotation.expand(targets.shape[:-1] + (3, 3))
            elif rotation.shape[-3] != targets.shape[-2]:
                raise ValueError(f"rotation must have T = {targets.shape[-2]} steps; given {tuple(rotation.shape)}")
        qs, conv, err, iters = [], [], [], 0
        for t in range(targets.shape[-2]):  # sequential in time by construction (warm start)
            rot_t = None if rotation is None else rotation[..., t, :, :]
            res = self.ik(targets[..., t, :], q, rotation=rot_t, **kwargs)
            q = res.q
            qs.append(q)
            conv.append(res.converged)
            err.append(res.error)
            iters = max(iters, res.iterations)
        return IKResult(torch.stack(qs, -2), torch.stack(conv, -1), torch.stack(err, -1), iters)
