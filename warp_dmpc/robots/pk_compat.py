"""Compatibility shim around ``pytorch_kinematics`` (pk) MJCF loading.

WHY THIS SHIM EXISTS / WHEN TO DELETE IT
----------------------------------------
pk 0.10.0's MJCF loader has two bugs that bite us with mujoco 4:

1. ``pytorch_kinematics.mjcf.JOINT_TYPE_MAP`` is keyed by ``mujoco.mjtJoint``
   enum members, but ``_build_chain_recurse`` looks it up with
   ``joint.type[0]``, a ``numpy.int32``.  The enum's ``__eq__`` rejects numpy
   ints, so the dict lookup raises ``KeyError: np.int32(3)`` for every model
   with a joint.  Fix: rebind the map with plain ``int`` keys (``int == np.int32``
   works).  ``upstream_needs_joint_type_fix()`` reproduces the failure; a test
   asserts it is True so it fails the day upstream fixes it.
2. A hinge/slide ``<joint pos=...>`` (anchor not at the body origin) is modelled
   as ``body_offset @ Trans(jpos) @ R(q)``, missing the trailing
   ``Trans(-jpos)``.  Every frame below such a joint is then shifted by
   ``R(q) @ jpos``, even at q = 0.  ``upstream_needs_joint_pos_fix()`` probes it.
   In addition pk builds every offset with float32 ``Transform3d``s, so a chain
   ``.to(float64)`` only agrees with MuJoCo to about 1e-7.

``build_chain`` lets pk parse the model and then rewrites the frame offsets from
the compiled ``MjModel`` in the requested dtype, inserting a fixed frame named
after the body (offset ``Trans(-jpos)``) below every joint with a nonzero
anchor; that joint's frame becomes ``"<body>::joint_anchor"``.  So every frame
named after a body or site matches MuJoCo's ``xpos/xmat`` and
``site_xpos/site_xmat``.  Delete this module (and call pk directly) once both
``upstream_needs_*`` probes return False and float64 agreement is good enough.

Other facts and limits of pk's MJCF support:
- sites are fixed frames named exactly like the site, children of their body;
  bodies are frames named like the body; the root frame is ``"world"``.
- only hinge/slide joints, at most one per body (ball/free joints raise).
- meshes must be handed over as ``assets={filename: bytes}``.
- ``q`` is ordered like MuJoCo's joints (checked in ``build_chain``).
"""
from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytorch_kinematics as pk
import pytorch_kinematics.mjcf as pk_mjcf
import torch
from pytorch_kinematics.frame import Frame, Joint, Link
from pytorch_kinematics.transforms import Transform3d

from warp_dmpc.robots.model import standalone_xml  # noqa: F401  (callers read it from here)

_UPSTREAM_JOINT_TYPE_MAP = pk_mjcf.JOINT_TYPE_MAP  # captured before any patch
_PROBE_XML = """<mujoco><worldbody><body name="b"><joint name="j" pos="0.1 0 0"/>
<geom size="0.1"/><site name="s"/></body></worldbody></mujoco>"""

__all__ = ["upstream_needs_joint_type_fix", "upstream_needs_joint_pos_fix",
           "apply_joint_type_fix", "build_chain", "standalone_xml",
           "flange_pose_and_jacobian", "link_positions"]


def upstream_needs_joint_type_fix() -> bool:
    """True while upstream pk's own map still raises KeyError on a hinge MJCF."""
    patched, pk_mjcf.JOINT_TYPE_MAP = pk_mjcf.JOINT_TYPE_MAP, _UPSTREAM_JOINT_TYPE_MAP
    try:
        pk.build_chain_from_mjcf(_PROBE_XML)
        return False
    except KeyError:
        return True
    finally:
        pk_mjcf.JOINT_TYPE_MAP = patched


def apply_joint_type_fix() -> None:
    """Idempotently rebind ``pk.mjcf.JOINT_TYPE_MAP`` with plain ``int`` keys."""
    pk_mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in pk_mjcf.JOINT_TYPE_MAP.items()}


def upstream_needs_joint_pos_fix() -> bool:
    """True while pk misplaces frames below a joint with a nonzero ``pos``."""
    apply_joint_type_fix()
    chain = pk.build_chain_from_mjcf(_PROBE_XML)
    t = chain.forward_kinematics_tensor(torch.zeros(1, 1))[chain.frame_to_idx["s"]]
    return bool(t[0, :3, 3].abs().max() > 1e-6)  # MuJoCo: the site is at the origin


def _tf(dtype, pos=None, quat=None) -> Transform3d:
    t = lambda a: None if a is None else torch.as_tensor(np.asarray(a, np.float64), dtype=dtype)
    return Transform3d(dtype=dtype, pos=t(pos), rot=t(quat))


def _fix_frames(m: mujoco.MjModel, frame: Frame, dtype) -> None:
    """Rewrite pk's frame offsets from ``m`` in ``dtype``; fix joint anchors."""
    if frame.joint.name is None and frame.name != m.body(0).name:  # a site frame
        s = m.site(frame.name)
        frame.link.offset = _tf(dtype, s.pos, s.quat)
        frame.joint = Joint(dtype=dtype)
        return
    b = m.body(frame.name)
    frame.link.offset = _tf(dtype, b.pos, b.quat)
    for child in frame.children:
        _fix_frames(m, child, dtype)
    if frame.joint.joint_type == "fixed":
        frame.joint = Joint(frame.joint.name, dtype=dtype)
        return
    j = m.joint(int(b.jntadr[0]))
    limits = (float(j.range[0]), float(j.range[1])) if m.jnt_limited[j.id] else None
    frame.joint = Joint(j.name, offset=_tf(dtype, j.pos), joint_type=frame.joint.joint_type,
                        axis=torch.as_tensor(j.axis, dtype=dtype), dtype=dtype, limits=limits)
    if np.any(j.pos != 0):  # undo the anchor translation for the body's origin and children
        origin = Frame(b.name, Link(b.name, _tf(dtype, -j.pos), frame.link.visuals),
                       Joint(b.name + "_origin_fixed_joint", dtype=dtype))
        origin.children, frame.children = frame.children, [origin]
        frame.name = frame.link.name = b.name + "::joint_anchor"
        frame.link.visuals = ()


def build_chain(mjcf_xml: str, end_frame: str | None = None, dtype=torch.float64,
                assets: dict | None = None) -> pk.Chain:
    """Build a CPU pk chain (``pk.SerialChain`` to ``end_frame`` if given) in ``dtype``."""
    apply_joint_type_fix()
    m = mujoco.MjModel.from_xml_string(mjcf_xml, assets=assets)
    names = [m.body(i).name for i in range(m.nbody)] + [m.site(i).name for i in range(m.nsite)]
    jnames = [m.joint(i).name for i in range(m.njnt)]
    if "" in names or "" in jnames or len(set(names)) != len(names) or len(set(jnames)) != len(jnames):
        raise ValueError("pk needs unique, non-empty names for all bodies, sites and joints")
    raw = pk.build_chain_from_mjcf(mjcf_xml, assets=assets)
    root = raw._root
    _fix_frames(m, root, dtype)
    chain = pk.Chain(root, dtype=dtype).to(dtype=dtype, device="cpu")
    if chain.get_joint_parameter_names() != jnames:
        raise ValueError("pk joint order differs from MuJoCo's")
    if end_frame is not None:
        chain = pk.SerialChain(chain, end_frame, dtype=dtype).to(dtype=dtype, device="cpu")
    return chain


@functools.lru_cache(maxsize=32)
def _cached(mjcf_xml: str, end_frame, dtype, assets_key):
    """(full chain, serial chain to end_frame or None, its joint columns, qpos0 [n])."""
    assets = dict(assets_key) if assets_key else None
    full = build_chain(mjcf_xml, None, dtype, assets)
    m = mujoco.MjModel.from_xml_string(mjcf_xml, assets=assets)
    # pk turns a joint by q, MuJoCo by q - qpos0 (the joint's `ref`): shift before calling pk.
    qpos0 = torch.tensor(m.qpos0[m.jnt_qposadr], dtype=dtype)
    if end_frame is None:
        return full, None, None, qpos0
    serial = build_chain(mjcf_xml, end_frame, dtype, assets)
    names = full.get_joint_parameter_names()
    cols = torch.tensor([names.index(n) for n in serial.get_joint_parameter_names()], dtype=torch.long)
    return full, serial, cols, qpos0


def _key(assets):
    return tuple(sorted(assets.items())) if assets else None


def flange_pose_and_jacobian(mjcf_xml: str, q: torch.Tensor, site: str = "flange",
                             assets: dict | None = None):
    """World pose and geometric Jacobian of ``site`` for ``q`` [K, n] (MuJoCo joint order).

    Returns ``pos [K,3]``, ``rot [K,3,3]`` and ``jac [K,6,n]``: rows 0:3 are the
    world-frame linear velocity of the site origin (MuJoCo ``jacp``), rows 3:6
    the world-frame angular velocity (``jacr``).  Joints that do not move the
    site get zero columns.  Chains are cached per (xml, site, dtype, assets).
    """
    _, serial, cols, qpos0 = _cached(mjcf_xml, site, q.dtype, _key(assets))
    jac_s, pose = serial.jacobian_tensor((q - qpos0)[:, cols], ret_eef_pose=True)
    jac = q.new_zeros(q.shape[0], 6, q.shape[1])
    jac[:, :, cols] = jac_s
    return pose[:, :3, 3], pose[:, :3, :3], jac


def link_positions(mjcf_xml: str, q: torch.Tensor, body_names, assets: dict | None = None):
    """World positions [K, len(body_names), 3] of the named body (or site) frames."""
    full, _, _, qpos0 = _cached(mjcf_xml, None, q.dtype, _key(assets))
    idx = full.get_frame_indices(*body_names)
    return full.forward_kinematics_tensor(q - qpos0)[idx, :, :3, 3].transpose(0, 1)
