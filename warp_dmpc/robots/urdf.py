"""URDF input: the arm of a ROS description package as the MJCF the rest of warp-dmpc reads.

Most arms come as a URDF: `package://NAME/...` mesh paths, the tool frame as a fixed link
(`tool0`, `panda_hand_tcp`), a gripper's fingers on the same tree. `import_urdf` writes the MJCF
of the serial chain from the base to the flange link itself, with every number carried at full
precision (MuJoCo's own URDF import and `MjSpec.to_xml` round them to 6 digits):

- each link a body placed by its joint's origin; each revolute (hinge) or continuous joint on the
  chain a hinge about its axis, with the URDF's range, damping and friction; fixed links are
  bodies of their own (the rest of warp-dmpc welds them to their moving parent);
- `<limit effort>` a torque motor's range, `<limit velocity>` the `velocity_limit` numeric;
- the flange link carries a site (`site_name`: `flange` unless a link has that name) at its origin;
- movable joints off the chain (a gripper's fingers) are frozen at their default position (0, or
  the nearest end of their range), with a note;
- the dynamics come from each link's `<inertial>`; geometry only draws the arm (videos): meshes
  MuJoCo reads (STL, OBJ) are kept, never colliding and never adding mass; others are dropped
  with a note;
- the `home` keyframe is a group state of the package's SRDF where there is one, else the best
  conditioned of a few thousand seeded poses in the joint ranges (see `_conditioned_home`).

What cannot be modelled is refused naming the element: a floating or planar joint, a prismatic or
mimic joint on the chain, a branch of the chain with no `--flange` to pick a side, an unknown link.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from warp_dmpc.core.errors import ModelFormatError

MOVING_TYPES = ("revolute", "continuous")
MUJOCO_MESHES = (".stl", ".obj", ".msh")
HOME_STATES = ("home", "ready", "default", "zero")  # SRDF group states tried in this order
HOME_SAMPLES = 4096
TIMESTEP = 0.001  # s, as the shipped models: Euler at 1 ms
MAX_URDF_BYTES = 64 << 20


@dataclass(frozen=True)
class UrdfImport:
    """The MJCF text of a URDF's chain, its flange link, the site on it, and what was changed."""

    mjcf: str
    flange: str
    site: str
    notes: tuple[str, ...]


@dataclass
class _Joint:
    name: str
    type: str
    parent: str
    child: str
    xyz: np.ndarray
    rot: np.ndarray
    axis: np.ndarray
    lower: float | None
    upper: float | None
    effort: float | None
    velocity: float | None
    damping: float
    friction: float
    mimic: bool


def site_name(taken) -> str:
    """The name of the site added on a flange link or body: `flange`, else `flange_1`, ... past the
    names taken (pytorch-kinematics needs bodies and sites named apart)."""
    taken = set(taken)
    return next(name for name in ("flange", *(f"flange_{i}" for i in range(1, len(taken) + 2))) if name not in taken)


def package_roots(package_path: str = "") -> list[Path]:
    """Folders searched for `package://NAME`: `package_path` (os.pathsep-separated), then ROS_PACKAGE_PATH."""
    parts = [p for text in (package_path, os.environ.get("ROS_PACKAGE_PATH", "")) for p in text.split(os.pathsep)]
    return [Path(p).expanduser() for p in parts if p.strip()]


def resolve_uri(uri: str, urdf: Path, package_path: str = "") -> Path:
    """The file a URDF names: `package://NAME/REST` as REST in the folder of package NAME (a folder
    NAME under a root of `package_roots`, a root that is itself NAME, or a folder NAME above the
    URDF: a description package holds its own URDF), `file://` and plain paths as given (relative
    to the URDF). An unknown package is refused naming it and where it was looked for."""
    if uri.startswith("package://"):
        name, _, rest = uri[len("package://"):].partition("/")
        roots = package_roots(package_path)
        for root in roots:
            if (root / name).is_dir():
                return root / name / rest
            if root.name == name and root.is_dir():
                return root / rest
        for folder in urdf.resolve().parents:
            if folder.name == name:
                return folder / rest
        looked = ", ".join(str(r) for r in roots) or "none given"
        raise ModelFormatError(f"{urdf}: package {name!r} (in {uri}) not found: give the folder that holds it "
                               f"with --package-path or ROS_PACKAGE_PATH (searched: {looked}; and the URDF's own folders)")
    if uri.startswith("file://"):
        uri = uri[len("file://"):]
    path = Path(uri).expanduser()
    return path if path.is_absolute() else urdf.parent / path


def rpy_matrix(rpy) -> np.ndarray:
    """URDF's roll-pitch-yaw: fixed-axis X, then Y, then Z (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, axis, angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def _quat(rot: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=np.float64).reshape(9))
    return quat


def _num(x: float) -> str:
    return repr(float(x))  # the shortest text that reads back as the same float


def _nums(values) -> str:
    return " ".join(_num(v) for v in values)


def _floats(text: str | None, count: int, where: str, default=None) -> np.ndarray:
    if text is None:
        if default is None:
            raise ModelFormatError(f"{where}: missing")
        return np.array(default, dtype=np.float64)
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise ModelFormatError(f"{where}: expected {count} numbers, got {text!r}") from None
    if values.shape != (count,) or not np.isfinite(values).all():
        raise ModelFormatError(f"{where}: expected {count} finite numbers, got {text!r}")
    return values


def _float(element, attr: str, where: str) -> float | None:
    if element is None or element.get(attr) is None:
        return None
    return float(_floats(element.get(attr), 1, f"{where} {attr}")[0])


def _origin(element, where: str) -> tuple[np.ndarray, np.ndarray]:
    origin = element.find("origin") if element is not None else None
    if origin is None:
        return np.zeros(3), np.eye(3)
    return (_floats(origin.get("xyz"), 3, f"{where} origin xyz", (0, 0, 0)),
            rpy_matrix(_floats(origin.get("rpy"), 3, f"{where} origin rpy", (0, 0, 0))))


def _read_joint(e, path: Path) -> _Joint:
    name = e.get("name", "")
    where = f"{path}: joint {name!r}"
    parent, child = e.find("parent"), e.find("child")
    if parent is None or child is None or not parent.get("link") or not child.get("link"):
        raise ModelFormatError(f"{where}: needs <parent link=...> and <child link=...>")
    xyz, rot = _origin(e, where)
    axis = _floats(e.find("axis").get("xyz") if e.find("axis") is not None else None, 3, f"{where} axis", (1, 0, 0))
    if e.get("type") in MOVING_TYPES + ("prismatic",):
        norm = np.linalg.norm(axis)
        if norm < 1e-9:
            raise ModelFormatError(f"{where}: its axis is zero")
        axis = axis / norm
    limit, dynamics = e.find("limit"), e.find("dynamics")
    return _Joint(name=name, type=e.get("type", ""), parent=parent.get("link"), child=child.get("link"),
                  xyz=xyz, rot=rot, axis=axis,
                  lower=_float(limit, "lower", where), upper=_float(limit, "upper", where),
                  effort=_float(limit, "effort", where), velocity=_float(limit, "velocity", where),
                  damping=_float(dynamics, "damping", where) or 0.0,
                  friction=_float(dynamics, "friction", where) or 0.0,
                  mimic=e.find("mimic") is not None)


def _parse(path: Path) -> tuple[ET.Element, dict[str, ET.Element], list[_Joint]]:
    if path.stat().st_size > MAX_URDF_BYTES:
        raise ModelFormatError(f"{path}: {path.stat().st_size / 2**20:.0f} MB is larger than a URDF can be "
                               f"({MAX_URDF_BYTES >> 20} MB)")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ModelFormatError(f"{path}: not valid XML: {exc}") from None
    if root.tag != "robot":
        raise ModelFormatError(f"{path}: not a URDF (its root element is <{root.tag}>, not <robot>)")
    links = {}
    for e in root.findall("link"):
        if e.get("name") in links or not e.get("name"):
            raise ModelFormatError(f"{path}: link name {e.get('name')!r} is empty or repeated")
        links[e.get("name")] = e
    joints = [_read_joint(e, path) for e in root.findall("joint")]
    for j in joints:
        for link in (j.parent, j.child):
            if link not in links:
                raise ModelFormatError(f"{path}: joint {j.name!r} names link {link!r}, which the URDF does not define")
        if j.type in ("floating", "planar"):
            raise ModelFormatError(f"{path}: joint {j.name!r} is {j.type}: only a fixed-base arm of revolute joints "
                                   "is supported (a floating base is not)")
        if j.type not in MOVING_TYPES + ("prismatic", "fixed"):
            raise ModelFormatError(f"{path}: joint {j.name!r} has unknown type {j.type!r}")
    children = [j.child for j in joints]
    if len(set(children)) != len(children):
        twice = next(c for c in children if children.count(c) > 1)
        raise ModelFormatError(f"{path}: link {twice!r} is the child of two joints: a URDF is a tree")
    return root, links, joints


def _root_link(path: Path, links: dict, joints: list[_Joint]) -> str:
    roots = [name for name in links if name not in {j.child for j in joints}]
    if len(roots) != 1:
        raise ModelFormatError(f"{path}: expected one root link, found {len(roots)} ({', '.join(roots[:4])})")
    return roots[0]


def _default_flange(path: Path, root: str, joints: list[_Joint]) -> str:
    """The child link of the last revolute joint, where the revolute joints make one chain."""
    below: dict[str, list[_Joint]] = {}
    for j in joints:
        below.setdefault(j.parent, []).append(j)

    def moves(link: str) -> bool:  # a revolute joint at or below this link
        return any(j.type in MOVING_TYPES or moves(j.child) for j in below.get(link, []))

    link = root
    while True:
        onward = [j for j in below.get(link, []) if j.type in MOVING_TYPES or moves(j.child)]
        if not onward:
            return link
        if len(onward) > 1:
            raise ModelFormatError(f"{path}: the chain branches at link {link!r} into "
                                   f"{' and '.join(repr(j.child) for j in onward[:3])}: name the tool frame with --flange")
        link = onward[0].child


def _chain(path: Path, root: str, flange: str, joints: list[_Joint], links: dict) -> list[_Joint]:
    if flange not in links:
        raise ModelFormatError(f"{path}: no link named {flange!r} (the flange): expected one of {', '.join(links)}")
    parent_joint = {j.child: j for j in joints}
    chain, link = [], flange
    while link != root:
        chain.append(parent_joint[link])
        link = parent_joint[link].parent
    return chain[::-1]


def _frozen_angle(j: _Joint) -> float:
    lo = -math.inf if j.lower is None or j.type == "continuous" else j.lower
    hi = math.inf if j.upper is None or j.type == "continuous" else j.upper
    return min(max(0.0, lo), hi)


def _geometry(link: ET.Element, path: Path, package_path: str, notes: list[str], meshes: dict) -> list[str]:
    """`<geom>`s drawing a link: its visual elements where MuJoCo reads them all, else its collision ones."""
    name = link.get("name")
    for tag in ("visual", "collision"):
        geoms, usable = [], True
        for i, e in enumerate(link.findall(tag)):
            where = f"{path}: link {name!r} {tag} {i}"
            xyz, rot = _origin(e, where)
            shape = e.find("geometry")
            shape = shape[0] if shape is not None and len(shape) else None
            place = f'pos="{_nums(xyz)}" quat="{_nums(_quat(rot))}" contype="0" conaffinity="0" group="1"'
            if shape is None:
                continue
            if shape.tag == "box":
                size = _floats(shape.get("size"), 3, f"{where} box size") / 2
                geoms.append(f'<geom type="box" size="{_nums(size)}" {place}/>')
            elif shape.tag == "cylinder":
                r, h = _float(shape, "radius", where), _float(shape, "length", where)
                geoms.append(f'<geom type="cylinder" size="{_num(r)} {_num(h / 2)}" {place}/>')
            elif shape.tag == "sphere":
                geoms.append(f'<geom type="sphere" size="{_num(_float(shape, "radius", where))}" {place}/>')
            elif shape.tag == "mesh":
                file = resolve_uri(shape.get("filename", ""), path, package_path)
                if file.suffix.lower() not in MUJOCO_MESHES or not file.is_file():
                    usable = False
                    continue
                scale = _floats(shape.get("scale"), 3, f"{where} mesh scale", (1, 1, 1))
                key = (str(file.resolve()), tuple(scale))
                mesh = meshes.setdefault(key, f"mesh{len(meshes)}")
                geoms.append(f'<geom type="mesh" mesh="{mesh}" {place}/>')
        if usable and geoms:
            return geoms
        if geoms and tag == "collision":
            return geoms
    dropped = [e for tag in ("visual", "collision") for e in link.iter(tag)]
    if dropped:
        notes.append(f"link {name!r}: its meshes are not drawn (not found or not STL/OBJ)")
    return []


def _inertial(link: ET.Element, path: Path) -> str:
    e = link.find("inertial")
    where = f"{path}: link {link.get('name')!r} inertial"
    if e is None:
        return ""
    mass = _float(e.find("mass"), "value", where) or 0.0
    if mass < 0:
        raise ModelFormatError(f"{where}: negative mass {mass}")
    if mass == 0.0:
        return ""
    xyz, rot = _origin(e, where)
    i = e.find("inertia")
    xx, yy, zz, xy, xz, yz = ((_float(i, k, where) or 0.0) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz"))
    tensor = rot @ np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]) @ rot.T  # in the link's frame
    values = [tensor[0, 0], tensor[1, 1], tensor[2, 2], tensor[0, 1], tensor[0, 2], tensor[1, 2]]
    return f'<inertial pos="{_nums(xyz)}" mass="{_num(mass)}" fullinertia="{_nums(values)}"/>'


def _mjcf(path: Path, robot: ET.Element, links: dict, joints: list[_Joint], root: str, chain: list[_Joint],
          flange: str, package_path: str, notes: list[str], home: np.ndarray | None) -> str:
    on_chain = {j.name for j in chain}
    below: dict[str, list[_Joint]] = {}
    for j in joints:
        below.setdefault(j.parent, []).append(j)
    meshes: dict = {}
    lines: list[str] = []

    def body(j: _Joint, depth: int) -> None:
        pad = "  " * depth
        rot = j.rot
        if j.type != "fixed" and j.name not in on_chain:
            angle = _frozen_angle(j)
            notes.append(f"joint {j.name!r} is off the chain to {flange!r}: frozen at {angle:g}")
            if j.type == "prismatic":
                pos = j.xyz + j.rot @ (j.axis * angle)
            else:
                pos, rot = j.xyz, j.rot @ _axis_rotation(j.axis, angle)
        else:
            pos = j.xyz
        lines.append(f'{pad}<body name="{j.child}" pos="{_nums(pos)}" quat="{_nums(_quat(rot))}">')
        link = links[j.child]
        if (inertial := _inertial(link, path)):
            lines.append(f"{pad}  {inertial}")
        if j.name in on_chain and j.type != "fixed":
            limited = j.type == "revolute" and j.lower is not None and j.upper is not None
            rng = f' range="{_num(j.lower)} {_num(j.upper)}"' if limited else ""
            lines.append(f'{pad}  <joint name="{j.name}" type="hinge" axis="{_nums(j.axis)}"{rng} '
                         f'damping="{_num(j.damping)}" frictionloss="{_num(j.friction)}"/>')
        for geom in _geometry(link, path, package_path, notes, meshes):
            lines.append(f"{pad}  {geom}")
        if j.child == flange:
            lines.append(f'{pad}  <site name="{site_name(links)}" size="0.01" rgba="1 0 0 1"/>')
        for c in below.get(j.child, []):
            body(c, depth + 1)
        lines.append(f"{pad}</body>")

    lines.extend(f"    {geom}" for geom in _geometry(links[root], path, package_path, notes, meshes))  # the base
    for j in below.get(root, []):
        body(j, 2)
    moving = [j for j in chain if j.type != "fixed"]
    motors, speeds = [], []
    for j in moving:
        if j.effort is not None and j.effort > 0:
            motors.append(f'    <motor name="{j.name}_motor" joint="{j.name}" gear="1" '
                          f'ctrlrange="{_num(-j.effort)} {_num(j.effort)}"/>')
        else:
            notes.append(f"joint {j.name!r}: no effort limit in the URDF: its torque is unlimited")
            motors.append(f'    <motor name="{j.name}_motor" joint="{j.name}" gear="1"/>')
        speeds.append(j.velocity if j.velocity is not None and j.velocity > 0 else math.inf)
    assets = "".join(f'\n    <mesh name="{name}" file="{file}" scale="{_nums(scale)}"/>'
                     for (file, scale), name in meshes.items())
    numeric = (f'  <custom>\n    <numeric name="velocity_limit" data="{_nums(speeds)}"/>\n  </custom>\n'
               if all(math.isfinite(s) for s in speeds) else "")
    if not numeric:
        notes.append("some joints have no velocity limit in the URDF: no speed limit is enforced")
    key = f'  <keyframe>\n    <key name="home" qpos="{_nums(home)}"/>\n  </keyframe>\n' if home is not None else ""
    return (f'<!-- Written by warp-dmpc from {path.name} (URDF), flange {flange!r}. -->\n'
            f'<mujoco model="{robot.get("name", path.stem)}">\n'
            f'  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>\n'
            f'  <option timestep="{_num(TIMESTEP)}" integrator="Euler"/>\n'
            f'  <asset>{assets}\n  </asset>\n'
            f'  <worldbody>\n    <light name="top" pos="0 0 2" dir="0 0 -1" directional="true"/>\n'
            + "\n".join(lines) + "\n  </worldbody>\n"
            '  <actuator>\n' + "\n".join(motors) + "\n  </actuator>\n" + numeric + key + "</mujoco>\n")


def _srdf_home(path: Path, names: list[str]) -> tuple[np.ndarray, str] | None:
    """A group state of the SRDF beside the URDF (ROS's layout: PKG/urdf/X.urdf, PKG/srdf/X.srdf)
    that sets every chain joint, by the names in HOME_STATES, else the first such."""
    for srdf in (path.with_suffix(".srdf"), path.parent.parent / "srdf" / f"{path.stem}.srdf"):
        if not srdf.is_file():
            continue
        try:
            states = ET.parse(srdf).getroot().findall("group_state")
        except ET.ParseError:
            continue
        found = []
        for s in states:
            values = {j.get("name"): j.get("value") for j in s.findall("joint")}
            if all(n in values for n in names):
                try:
                    found.append((s.get("name", ""), np.array([float(values[n]) for n in names])))
                except (TypeError, ValueError):
                    continue
        found.sort(key=lambda item: HOME_STATES.index(item[0]) if item[0] in HOME_STATES else len(HOME_STATES))
        if found and np.isfinite(found[0][1]).all():
            return found[0][1], f"home: group state {found[0][0]!r} of {srdf.name}"
    return None


def _conditioned_home(model: mujoco.MjModel) -> tuple[np.ndarray, float]:
    """The seeded pose, among HOME_SAMPLES in the inner 80 % of the joint ranges (a full turn read
    as -pi..pi), whose flange Jacobian has the largest smallest singular value (6 rows for six or
    more joints, else the 3 position rows), with the flange above the first joint: far from
    singular poses and from the joint limits, so the paths fitted around it are reachable."""
    n = model.njnt
    lo = np.where(model.jnt_limited, model.jnt_range[:, 0], -np.pi).clip(-np.pi, np.pi)
    hi = np.where(model.jnt_limited, model.jnt_range[:, 1], np.pi).clip(-np.pi, np.pi)
    mid, half = (lo + hi) / 2, 0.4 * (hi - lo)
    q = np.random.default_rng(0).uniform(mid - half, mid + half, (HOME_SAMPLES, n))
    q[0] = np.clip(0.0, mid - half, mid + half)
    data = mujoco.MjData(model)
    site = 0  # the flange's, the model's only site
    rows = 6 if n >= 6 else 3
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    best, best_score = q[0], -1.0
    for k in range(HOME_SAMPLES):
        data.qpos[:] = q[k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        if data.site_xpos[site, 2] < data.xanchor[0, 2]:
            continue
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        score = float(np.linalg.svd(np.vstack([jacp, jacr])[:rows], compute_uv=False)[-1])
        if score > best_score:
            best, best_score = q[k].copy(), score
    return best, best_score


def import_urdf(path: Path, flange: str | None = None, package_path: str = "") -> UrdfImport:
    """The MJCF of the URDF at `path` from its root link to `flange` (a link; default: the child
    link of the last revolute joint). Raises ModelFormatError naming what cannot be modelled."""
    path = Path(path)
    robot, links, joints = _parse(path)
    root = _root_link(path, links, joints)
    flange = flange or _default_flange(path, root, joints)
    chain = _chain(path, root, flange, joints, links)
    for j in chain:
        if j.type == "prismatic":
            raise ModelFormatError(f"{path}: joint {j.name!r} on the chain to {flange!r} is prismatic: only revolute "
                                   "and continuous joints are supported")
        if j.mimic and j.type != "fixed":
            raise ModelFormatError(f"{path}: joint {j.name!r} on the chain to {flange!r} mimics another joint: "
                                   "not supported")
    names = [j.name for j in chain if j.type != "fixed"]
    if not names:
        raise ModelFormatError(f"{path}: no revolute joint between {root!r} and {flange!r}")
    notes: list[str] = []
    text = _mjcf(path, robot, links, joints, root, chain, flange, package_path, notes, home=None)
    try:
        model = mujoco.MjModel.from_xml_string(text)
    except Exception as exc:
        reason = "; ".join(line.strip() for line in str(exc).splitlines()[:2] if line.strip())
        raise ModelFormatError(f"{path}: MuJoCo cannot load its chain: {reason}") from None
    found = _srdf_home(path, names)
    if found is not None:
        home, note = found
    else:
        home, score = _conditioned_home(model)
        note = (f"home: no SRDF group state; the best-conditioned of {HOME_SAMPLES} seeded poses "
                f"(smallest singular value of the flange Jacobian {score:.3f})")
    notes.append(note)
    notes = list(dict.fromkeys(notes))  # the drawing notes repeat per link
    return UrdfImport(_mjcf(path, robot, links, joints, root, chain, flange, package_path, [], home), flange,
                      site_name(links), tuple(notes))
