"""`RobotModel`: the parameters of a fixed-base serial chain of hinge joints, read from MuJoCo.

The chain is read from a compiled `mujoco.MjModel`, never from the XML text, so any MJCF MuJoCo
accepts (meshes, defaults, includes) loads the same way. Conventions:

- link i is the i-th MuJoCo body that carries a joint; its frame is that body's frame;
- bodies without a joint are welded to their nearest moving ancestor: their inertia is merged into
  that link (bodies welded to the world are part of the fixed base and are ignored);
- `tree_pos[i]`, `tree_quat[i]` (w x y z) place link i's frame, at joint angle `qpos_ref[i]`,
  in link i-1's frame (link 0: in the world frame), composing any welded bodies between them;
- the hinge of link i turns about `joint_axis[i]` through `joint_anchor[i]`, both in link i's
  frame, by the angle q[i] - qpos_ref[i] (MuJoCo's qpos0);
- `mass`, `com`, `inertia` are the merged rigid body of link i in its own frame (inertia about
  the centre of mass);
- `wrench_point[i]` is the MuJoCo body's own centre of mass in link i's frame: where MuJoCo's
  `xfrc_applied` acts.
"""

from __future__ import annotations

import atexit
import hashlib
import re
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.errors import ModelFormatError, UnknownLinkError, UnknownRobotError
from warp_dmpc.robots.urdf import import_urdf, site_name

MODELS_DIR = Path(__file__).parent / "models"
SHIPPED_ROBOTS = ("ur5e", "panda", "planar2")
FLANGE_SITE = "flange"
HOME_KEY = "home"
VELOCITY_LIMIT_NUMERIC = "velocity_limit"

_INTEGRATOR_NAMES = {
    int(mujoco.mjtIntegrator.mjINT_EULER): "Euler",
    int(mujoco.mjtIntegrator.mjINT_RK4): "RK4",
    int(mujoco.mjtIntegrator.mjINT_IMPLICIT): "implicit",
    int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST): "implicitfast",
}
_JOINT_TYPE_NAMES = {
    int(mujoco.mjtJoint.mjJNT_FREE): "free",
    int(mujoco.mjtJoint.mjJNT_BALL): "ball",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
}


def resolve_mjcf(name_or_path: str | Path) -> Path:
    """The model file (MJCF, or URDF by its suffix) of a shipped robot name, or an existing path.
    Raises UnknownRobotError."""
    text = str(name_or_path)
    if text in SHIPPED_ROBOTS:
        return MODELS_DIR / f"{text}.xml"
    path = Path(text).expanduser()
    if text and (path.suffix.lower() in (".xml", ".urdf") or path.exists()):
        kind = "URDF" if is_urdf(path) else "MJCF"
        if path.is_dir():
            raise UnknownRobotError(f"{path} is a directory, not an {kind} file")
        if not path.is_file():
            raise UnknownRobotError(f"{kind} file not found: {path}")
        return path.resolve()
    raise UnknownRobotError(
        f"unknown robot {text!r}: expected one of {', '.join(SHIPPED_ROBOTS)} or a path to an MJCF or URDF file"
    )


def is_urdf(path: str | Path) -> bool:
    return Path(path).suffix.lower() == ".urdf"


_CARRIED: list[Path] = []


def _carried_folder() -> Path:
    """This process's private folder of MJCF files carried by datasets, removed at exit."""
    if not _CARRIED:
        folder = Path(tempfile.mkdtemp(prefix="warp-dmpc-mjcf-"))
        atexit.register(shutil.rmtree, folder, True)
        _CARRIED.append(folder)
    return _CARRIED[0]


def as_robot(robot: "str | Path | RobotModel") -> "RobotModel":
    """A RobotModel as it is, or the shipped name or model file it names (its default flange)."""
    return robot if isinstance(robot, RobotModel) else RobotModel.from_mjcf(robot)


def dataset_robot(dataset, robot: str | Path | None = None, package_path: str = "") -> "RobotModel":
    """The robot a dataset (anything with `attrs` and `url`) was made with: by the MJCF text it
    carries and its flange (`RobotModel.from_carried_mjcf`; a robot name in it never opens a file
    here), or `robot` (a shipped name, an MJCF or a URDF path) where given, for a model whose
    meshes or includes the dataset does not carry."""
    a = dataset.attrs
    frame, site = a.get("flange", FLANGE_SITE), a.get("flange_site", a.get("flange", FLANGE_SITE))
    if not (isinstance(frame, str) and frame and isinstance(site, str) and site):
        raise ConfigError(f"{dataset.url}: its flange attributes are not names: {frame!r}, {site!r}")
    if robot is not None:
        return RobotModel.from_mjcf(robot, flange=frame, package_path=package_path)
    if not isinstance(a.get("robot"), str) or not isinstance(a.get("mjcf"), str):
        raise ConfigError(f"{dataset.url}: names no robot with its MJCF (attributes robot, mjcf)")
    carried = RobotModel.from_carried_mjcf(a["robot"], a["mjcf"], a.get("mjcf_sha256"), where=str(dataset.url),
                                           flange=site)
    return replace(carried, flange_frame=frame)


def load_mjmodel(name_or_path: str | Path) -> mujoco.MjModel:
    """Compile the MJCF of a robot name or path with MuJoCo. Raises ModelFormatError."""
    path = resolve_mjcf(name_or_path)
    if is_urdf(path):
        raise ModelFormatError(f"{path}: a URDF; read it with RobotModel.from_mjcf, which writes its MJCF")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # mujoco raises ValueError with a multi-line message: keep it on one line
        lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
        reason = "; ".join(lines[:2]) if lines else type(exc).__name__
        raise ModelFormatError(f"MuJoCo cannot load {path}: {reason}") from exc


def _write_private(name: str, xml: str) -> Path:
    """`xml` as NAME.xml in this process's private folder (one subfolder per content)."""
    data = xml.encode("utf-8")
    path = _carried_folder() / hashlib.sha256(data).hexdigest()[:16] / f"{name}.xml"
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        path.write_bytes(data)
    return path


def standalone_xml(mjcf_path) -> str:
    """The MJCF at `mjcf_path` as an XML string that compiles from a string anywhere: asset
    folders (meshdir, texturedir, assetdir) and included files made absolute. pytorch-kinematics
    compiles from a string, which has no folder to resolve relative paths against. The XML text
    is otherwise kept as written (MjSpec.to_xml would round its numbers)."""

    path = Path(mjcf_path).resolve()
    root = ET.fromstring(path.read_text())
    compilers = root.findall("compiler") or [ET.SubElement(root, "compiler")]
    for compiler in compilers:
        if "assetdir" not in compiler.attrib:  # assetdir stands for both folders
            compiler.attrib.setdefault("meshdir", "")
            compiler.attrib.setdefault("texturedir", "")
        for attr in ("meshdir", "texturedir", "assetdir"):
            if attr in compiler.attrib:
                folder = Path(compiler.get(attr))
                compiler.set(attr, str(folder if folder.is_absolute() else (path.parent / folder).resolve()))
    for include in root.iter("include"):
        file = Path(include.get("file", ""))
        if not file.is_absolute():
            include.set("file", str((path.parent / file).resolve()))
    return ET.tostring(root, encoding="unicode")


def _with_site_on_body(path: Path, body: str, site: str) -> str:
    """The MJCF at `path`, made to compile from anywhere, with a site named `site` at `body`'s origin."""
    root = ET.fromstring(standalone_xml(path))
    element = next((e for e in root.iter("body") if e.get("name") == body), None)
    if element is None:
        raise ModelFormatError(f"{path}: body {body!r} is in an included file: add <site name={body!r}/> to it")
    element.insert(0, ET.Element("site", name=site, size="0.01", rgba="1 0 0 1"))
    return ET.tostring(root, encoding="unicode")


def quat_to_mat(quat_wxyz: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    quat = np.asarray(quat_wxyz, dtype=np.float64)
    mujoco.mju_quat2Mat(mat, quat / np.linalg.norm(quat))
    return mat.reshape(3, 3)


def _mat_to_quat(mat: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(mat, dtype=np.float64).reshape(9))
    return quat


def _name(model: mujoco.MjModel, obj: mujoco.mjtObj, index: int) -> str:
    return mujoco.mj_id2name(model, obj, index) or f"#{index}"


RATED_PAYLOAD = {"ur5e": 5.0, "panda": 3.0}  # kg, the makers' rated payloads
UR5E_MOVING_MASS = 16.9949  # kg, the UR5e's links: another arm's rated payload is scaled from the UR5e's by its own


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A fixed-base serial chain of n hinge joints. Arrays are float64; shapes given per field."""

    name: str
    mjcf_path: Path
    mjcf_sha256: str
    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    link_body_ids: np.ndarray  # [n] MuJoCo body id of each link
    tree_pos: np.ndarray  # [n, 3]
    tree_quat: np.ndarray  # [n, 4] w x y z
    joint_axis: np.ndarray  # [n, 3] unit
    joint_anchor: np.ndarray  # [n, 3]
    qpos_ref: np.ndarray  # [n]
    mass: np.ndarray  # [n]
    com: np.ndarray  # [n, 3]
    inertia: np.ndarray  # [n, 3, 3] about the centre of mass, link frame
    wrench_point: np.ndarray  # [n, 3]
    armature: np.ndarray  # [n]
    damping: np.ndarray  # [n]
    stiffness: np.ndarray  # [n]
    spring_ref: np.ndarray  # [n]
    frictionloss: np.ndarray  # [n] MuJoCo models it as a constraint; not in the Warp kernels
    joint_range: np.ndarray  # [n, 2] (-inf, inf) where unlimited
    torque_limit: np.ndarray  # [n] symmetric bound, inf where none
    velocity_limit: np.ndarray  # [n] rad/s, inf where the MJCF gives none
    gravity: np.ndarray  # [3] zero where the MJCF disables gravity
    timestep: float
    integrator: str
    implicit_damping: bool  # MuJoCo's Euler treats joint damping implicitly unless eulerdamp is disabled
    flange_link: int
    flange_pos: np.ndarray  # [3] in the flange link's frame
    flange_quat: np.ndarray  # [4] w x y z, in the flange link's frame
    flange_site: str
    home_q: np.ndarray  # [n]
    body_to_link: dict[str, tuple[int, np.ndarray]] = field(default_factory=dict)
    """MuJoCo body name -> (link index or -1 for the fixed base, its centre of mass in that link's frame)."""
    flange_frame: str = ""
    """The tracked frame's name in the model the user gave: a URDF link, an MJCF site or body ("": `flange_site`)."""
    source_path: Path | None = None
    """The file the user named where it is not `mjcf_path` (a URDF, or an MJCF given a site for its flange)."""
    notes: tuple[str, ...] = ()
    """What reading the model changed or chose (frozen joints, undrawn meshes, the home pose)."""

    @property
    def n(self) -> int:
        return len(self.joint_names)

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())

    @property
    def rated_payload(self) -> float:
        """kg, the most the arm is rated to carry: the maker's (RATED_PAYLOAD), else the UR5e's 5 kg scaled by mass."""
        return RATED_PAYLOAD.get(self.name, RATED_PAYLOAD["ur5e"] * self.total_mass / UR5E_MOVING_MASS)

    def link_index(self, link: str) -> int:
        """Index of a link (a MuJoCo body that carries a joint). Raises UnknownLinkError with the choices.

        Bodies welded to a link are not links: wrench slot i acts at link i's own body's centre
        of mass (see `body_to_link` for where a welded body sits)."""
        if link not in self.link_names:
            raise UnknownLinkError(
                f"unknown link {link!r} of robot {self.name}: expected one of {', '.join(self.link_names)}"
            )
        return self.link_names.index(link)

    def point_on(self, name: str, point=(0.0, 0.0, 0.0)) -> tuple[int, np.ndarray]:
        """(link index, the point in that link's frame) of a point given in the frame of a link or
        of the flange site `name`. An unknown name is refused naming the choices."""
        point = np.asarray(point, dtype=np.float64)
        if name in (self.flange_site, self.flange_frame):
            return self.flange_link, self.flange_pos + self.flange_rot @ point
        return self.link_index(name), point

    def with_limits(self, joint_limits) -> "RobotModel":
        """This arm with narrower joint limits (`core.constraints.JointLimit`s: a work cell's safety
        limits): each joint's range, speed and torque limit the tighter of its own and the given. The
        MJCF, and so the plant, is unchanged. An unknown joint is refused naming the choices."""
        if not joint_limits:
            return self
        lo, hi = self.joint_range[:, 0].copy(), self.joint_range[:, 1].copy()
        speed, torque = self.velocity_limit.copy(), self.torque_limit.copy()
        for limit in joint_limits:
            if limit.joint not in self.joint_names:
                raise UnknownLinkError(f"unknown joint {limit.joint!r} of {self.name}: expected one of "
                                       f"{', '.join(self.joint_names)}")
            j = self.joint_names.index(limit.joint)
            lo[j], hi[j], speed[j] = max(lo[j], limit.lower), min(hi[j], limit.upper), min(speed[j], limit.speed)
            torque[j] = min(torque[j], limit.torque)
            if not lo[j] < hi[j]:
                raise ModelFormatError(f"joint {limit.joint}: the limit {limit} leaves no range inside "
                                       f"{self.joint_range[j].tolist()}")
        return replace(self, joint_range=np.stack([lo, hi], axis=1), velocity_limit=speed, torque_limit=torque)

    @property
    def tree_rot(self) -> np.ndarray:
        """[n, 3, 3] rotation matrices of `tree_quat`."""
        return np.array([quat_to_mat(q) for q in self.tree_quat])

    @property
    def flange_rot(self) -> np.ndarray:
        """[3, 3] rotation matrix of `flange_quat`."""
        return quat_to_mat(self.flange_quat)

    def mjmodel(self) -> mujoco.MjModel:
        """A fresh MuJoCo model compiled from the same file."""
        return load_mjmodel(self.mjcf_path)

    @classmethod
    def from_mjcf(cls, name_or_path: str | Path, flange: str | None = None, package_path: str = "") -> "RobotModel":
        """Read a shipped robot by name (`ur5e`, `panda`, `planar2`), any MJCF path, or a URDF path
        (`robots.urdf.import_urdf`; `package://` paths resolved through `package_path`).

        `flange` names the frame the controller tracks: a site, or a body (a link or a body welded
        to one; a site is added at its origin), of the MJCF [default: the site `flange`]; a link of
        the URDF [default: the child link of its last revolute joint].

        Raises UnknownRobotError for a name that is not a robot, ModelFormatError for a file
        MuJoCo rejects or one that is not a fixed-base serial chain of hinge joints.
        """
        path = resolve_mjcf(name_or_path)
        name = path.stem if str(name_or_path) not in SHIPPED_ROBOTS else str(name_or_path)
        if is_urdf(path):
            imported = import_urdf(path, flange, package_path)
            written = _write_private(name, imported.mjcf)
            robot = cls.from_mjmodel(load_mjmodel(written), name=name, path=written, flange_site=imported.site)
            return replace(robot, flange_frame=imported.flange, source_path=path, notes=imported.notes)
        flange = flange or FLANGE_SITE
        model = load_mjmodel(path)
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, flange) < 0 and \
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, flange) > 0:
            site = site_name([model.body(b).name for b in range(model.nbody)] + [model.site(s).name for s in range(model.nsite)])
            written = _write_private(name, _with_site_on_body(path, flange, site))
            robot = cls.from_mjmodel(load_mjmodel(written), name=name, path=written, flange_site=site)
            return replace(robot, flange_frame=flange, source_path=path,
                           notes=(f"flange: site {site!r} added at body {flange!r}'s origin",))
        return cls.from_mjmodel(model, name=name, path=path, flange_site=flange)

    @classmethod
    def from_carried_mjcf(cls, name: str, xml: str, sha256: str | None = None, where: str = "dataset",
                          flange: str = FLANGE_SITE) -> "RobotModel":
        """The robot a dataset or checkpoint names by the MJCF text it carries (`xml`, of hash
        `sha256`), never by a path on the reader's machine: a shipped robot whose file is that
        text, else that text written to a private folder of this process and read from there.
        Raises ModelFormatError for text that does not match its hash, a name that is not a plain
        file name, or an MJCF that needs files it does not carry (its meshes, its includes)."""
        data = xml.encode("utf-8") if isinstance(xml, str) else None
        if data is None:
            raise ModelFormatError(f"{where}: its MJCF is not text")
        digest = hashlib.sha256(data).hexdigest()
        if sha256 is not None and digest != sha256:
            raise ModelFormatError(f"{where}: its MJCF does not match its hash ({digest[:12]}, recorded {str(sha256)[:12]})")
        if name in SHIPPED_ROBOTS and hashlib.sha256((MODELS_DIR / f"{name}.xml").read_bytes()).hexdigest() == digest:
            return cls.from_mjcf(name, flange=flange)
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}", name):
            raise ModelFormatError(f"{where}: its robot name {name!r} is not a plain name")
        path = _write_private(name, xml)
        try:
            return cls.from_mjcf(path, flange=flange)
        except ModelFormatError as exc:
            raise ModelFormatError(f"{where}: its MJCF of {name!r} does not load on its own (it may need files it "
                                   f"does not carry; give the MJCF file with --robot): {exc}") from None

    @classmethod
    def from_mjmodel(
        cls, model: mujoco.MjModel, name: str, path: Path, flange_site: str = FLANGE_SITE
    ) -> "RobotModel":
        _refuse_unsupported(model, path)
        link_bodies = [b for b in range(1, model.nbody) if model.body_jntnum[b] > 0]
        if not link_bodies:
            raise ModelFormatError(f"{path}: no hinge joint found; a robot needs at least one")
        link_of_body = _link_of_each_body(model, link_bodies, path)
        n = len(link_bodies)

        # Pose of every body in the frame of the link it is welded to (at qpos0).
        pose_in_link: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for b in range(1, model.nbody):
            rot_local = quat_to_mat(model.body_quat[b])
            if model.body_jntnum[b] > 0:
                pose_in_link[b] = (np.zeros(3), np.eye(3))
                continue
            parent = int(model.body_parentid[b])
            p_pos, p_rot = pose_in_link.get(parent, (np.zeros(3), np.eye(3)))
            pose_in_link[b] = (p_pos + p_rot @ model.body_pos[b], p_rot @ rot_local)

        tree_pos, tree_quat = np.zeros((n, 3)), np.zeros((n, 4))
        for i, b in enumerate(link_bodies):
            parent = int(model.body_parentid[b])
            p_pos, p_rot = pose_in_link[parent] if parent > 0 else (np.zeros(3), np.eye(3))
            tree_pos[i] = p_pos + p_rot @ model.body_pos[b]
            tree_quat[i] = _mat_to_quat(p_rot @ quat_to_mat(model.body_quat[b]))

        mass, com, inertia = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))
        wrench_point = np.zeros((n, 3))
        body_to_link: dict[str, tuple[int, np.ndarray]] = {}
        for b in range(1, model.nbody):
            link = link_of_body[b]
            pos, rot = pose_in_link[b]
            body_com = pos + rot @ model.body_ipos[b]
            body_to_link[_name(model, mujoco.mjtObj.mjOBJ_BODY, b)] = (link, body_com)
            if link < 0:
                continue
            if model.body_jntnum[b] > 0:
                wrench_point[link] = body_com
            m_b = float(model.body_mass[b])
            if m_b <= 0.0:
                continue
            r_i = rot @ quat_to_mat(model.body_iquat[b])
            i_b = r_i @ np.diag(model.body_inertia[b]) @ r_i.T
            m_tot = mass[link] + m_b
            c_new = (mass[link] * com[link] + m_b * body_com) / m_tot
            inertia[link] = (
                _shift_inertia(inertia[link], mass[link], com[link] - c_new)
                + _shift_inertia(i_b, m_b, body_com - c_new)
            )
            mass[link], com[link] = m_tot, c_new

        joints = [int(model.body_jntadr[b]) for b in link_bodies]
        dofs = [int(model.jnt_dofadr[j]) for j in joints]
        qadr = [int(model.jnt_qposadr[j]) for j in joints]
        joint_range = np.array(
            [model.jnt_range[j] if model.jnt_limited[j] else (-np.inf, np.inf) for j in joints], dtype=np.float64
        )
        axis = np.array([model.jnt_axis[j] / np.linalg.norm(model.jnt_axis[j]) for j in joints])

        site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, flange_site)
        if site_id < 0:
            sites = [_name(model, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(model.nsite)]
            bodies = [_name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, model.nbody)]
            raise ModelFormatError(f"{path}: no site or body named {flange_site!r} (the flange the controller tracks): "
                                   f"sites {', '.join(sites) or 'none'}; links and bodies {', '.join(bodies)}")
        site_body = int(model.site_bodyid[site_id])
        flange_link = link_of_body[site_body] if site_body > 0 else -1
        if flange_link < 0:
            raise ModelFormatError(f"{path}: site {flange_site!r} is on the fixed base, not on a moving link")
        b_pos, b_rot = pose_in_link[site_body]
        flange_pos = b_pos + b_rot @ model.site_pos[site_id]
        flange_quat = _mat_to_quat(b_rot @ quat_to_mat(model.site_quat[site_id]))

        # What the MJCF's <flag> switches off is off in the model too.
        off = int(model.opt.disableflags)
        disabled = {name: bool(off & int(getattr(mujoco.mjtDisableBit, f"mjDSBL_{name}"))) for name in
                    ("GRAVITY", "DAMPER", "SPRING", "EULERDAMP")}
        damping = 0.0 if disabled["DAMPER"] else model.dof_damping[dofs].astype(np.float64)
        stiffness = 0.0 if disabled["SPRING"] else model.jnt_stiffness[joints].astype(np.float64)

        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEY)
        home_q = (model.key_qpos[key] if key >= 0 else model.qpos0)[qadr].astype(np.float64)

        return cls(
            name=name,
            mjcf_path=Path(path),
            mjcf_sha256=hashlib.sha256(Path(path).read_bytes()).hexdigest(),
            joint_names=tuple(_name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints),
            link_names=tuple(_name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in link_bodies),
            link_body_ids=np.array(link_bodies, dtype=np.int64),
            tree_pos=tree_pos,
            tree_quat=tree_quat,
            joint_axis=axis,
            joint_anchor=np.array([model.jnt_pos[j] for j in joints], dtype=np.float64),
            qpos_ref=model.qpos0[qadr].astype(np.float64),
            mass=mass,
            com=com,
            inertia=inertia,
            wrench_point=wrench_point,
            armature=model.dof_armature[dofs].astype(np.float64),
            damping=np.zeros(n) + damping,
            stiffness=np.zeros(n) + stiffness,
            spring_ref=model.qpos_spring[qadr].astype(np.float64),
            frictionloss=model.dof_frictionloss[dofs].astype(np.float64),
            joint_range=joint_range,
            torque_limit=_torque_limits(model, joints, path),
            velocity_limit=_velocity_limits(model, n, path),
            gravity=np.zeros(3) if disabled["GRAVITY"] else np.array(model.opt.gravity, dtype=np.float64),
            timestep=float(model.opt.timestep),
            integrator=_INTEGRATOR_NAMES.get(int(model.opt.integrator), str(int(model.opt.integrator))),
            implicit_damping=not disabled["EULERDAMP"],
            flange_link=flange_link,
            flange_pos=flange_pos,
            flange_quat=flange_quat,
            flange_site=flange_site,
            flange_frame=flange_site,
            home_q=home_q,
            body_to_link=body_to_link,
        )


def _shift_inertia(inertia_com: np.ndarray, mass: float, offset: np.ndarray) -> np.ndarray:
    """Parallel-axis theorem: inertia about a point `offset` away from the centre of mass."""
    return inertia_com + mass * (offset @ offset * np.eye(3) - np.outer(offset, offset))


def _refuse_unsupported(model: mujoco.MjModel, path: Path) -> None:
    for j in range(model.njnt):
        jtype = int(model.jnt_type[j])
        if jtype != int(mujoco.mjtJoint.mjJNT_HINGE):
            raise ModelFormatError(
                f"{path}: joint {_name(model, mujoco.mjtObj.mjOBJ_JOINT, j)!r} is a "
                f"{_JOINT_TYPE_NAMES.get(jtype, jtype)} joint; only hinge joints are supported"
            )
    for b in range(1, model.nbody):
        if model.body_jntnum[b] > 1:
            raise ModelFormatError(
                f"{path}: body {_name(model, mujoco.mjtObj.mjOBJ_BODY, b)!r} has {model.body_jntnum[b]} joints; "
                "give each hinge a body of its own"
            )
        if model.body_gravcomp[b] != 0:
            raise ModelFormatError(
                f"{path}: body {_name(model, mujoco.mjtObj.mjOBJ_BODY, b)!r} has gravcomp; not supported"
            )
    if model.ntendon:
        raise ModelFormatError(f"{path}: tendon {_name(model, mujoco.mjtObj.mjOBJ_TENDON, 0)!r}: tendons are not supported")
    if model.neq:
        raise ModelFormatError(
            f"{path}: equality constraint {_name(model, mujoco.mjtObj.mjOBJ_EQUALITY, 0)!r}: equality constraints are not supported"
        )
    for a in range(model.nu):
        if model.actuator_armature[a] != 0 or model.actuator_damping[a] != 0 or np.any(model.actuator_dampingpoly[a]):
            raise ModelFormatError(
                f"{path}: actuator {_name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)!r} has armature or damping; "
                "not supported: put them on the joint"
            )
    if model.opt.density != 0 or model.opt.viscosity != 0:
        raise ModelFormatError(f"{path}: fluid forces (option density/viscosity) are not supported")


def _link_of_each_body(model: mujoco.MjModel, link_bodies: list[int], path: Path) -> list[int]:
    """Link index each body is welded to (-1: the fixed base); refuses branches of moving bodies."""
    link_of_body = [-1] * model.nbody
    index = {b: i for i, b in enumerate(link_bodies)}
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[b])
        if b in index:
            expected = index[b] - 1
            if link_of_body[parent] != expected:
                prev = link_bodies[expected] if expected >= 0 else 0
                raise ModelFormatError(
                    f"{path}: body {_name(model, mujoco.mjtObj.mjOBJ_BODY, b)!r} branches off "
                    f"{_name(model, mujoco.mjtObj.mjOBJ_BODY, parent)!r}, not a descendant of "
                    f"{_name(model, mujoco.mjtObj.mjOBJ_BODY, prev)!r}: only a serial chain of moving bodies is supported"
                )
            link_of_body[b] = index[b]
        else:
            link_of_body[b] = link_of_body[parent]
    return link_of_body


def _torque_limits(model: mujoco.MjModel, joints: list[int], path: Path) -> np.ndarray:
    """Symmetric torque bound per joint: its actuatorfrcrange, else the sum over the torque motors
    on it (fixed gain, no bias) of forcerange or ctrlrange * gain times the gear; inf where none.
    Servos (a bias term) say nothing about the torque a joint can take and are not counted.
    A range or gain that is not finite is refused (ModelFormatError), never read as no limit."""
    for name, values in (("actuatorfrcrange", model.jnt_actfrcrange[joints]), ("forcerange", model.actuator_forcerange),
                         ("ctrlrange", model.actuator_ctrlrange), ("gear", model.actuator_gear[:, :1]),
                         ("gainprm", model.actuator_gainprm[:, :1])):
        bad = ~np.isfinite(np.asarray(values, dtype=np.float64))
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            owner = (_name(model, mujoco.mjtObj.mjOBJ_JOINT, joints[row]) if name == "actuatorfrcrange"
                     else _name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, row))
            raise ModelFormatError(f"{path}: {name} of {owner!r} is not finite: {np.asarray(values)[row].tolist()}")
    limits = np.full(len(joints), np.inf)
    for i, j in enumerate(joints):
        if model.jnt_actfrclimited[j]:
            limits[i] = float(np.max(np.abs(model.jnt_actfrcrange[j])))
            continue
        total, found = 0.0, False
        for a in range(model.nu):
            if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or model.actuator_trnid[a, 0] != j:
                continue
            if model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE:
                continue
            gear = abs(float(model.actuator_gear[a, 0]))
            if model.actuator_forcelimited[a]:
                total += float(np.max(np.abs(model.actuator_forcerange[a]))) * gear
            elif model.actuator_ctrllimited[a]:
                total += float(np.max(np.abs(model.actuator_ctrlrange[a]))) * gear * abs(model.actuator_gainprm[a, 0])
            else:
                total = np.inf
            found = True
        if found:
            limits[i] = total
    return limits


def _velocity_limits(model: mujoco.MjModel, n: int, path: Path) -> np.ndarray:
    numeric = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, VELOCITY_LIMIT_NUMERIC)
    if numeric < 0:
        return np.full(n, np.inf)
    adr, size = int(model.numeric_adr[numeric]), int(model.numeric_size[numeric])
    if size != n:
        raise ModelFormatError(f"{path}: custom numeric {VELOCITY_LIMIT_NUMERIC!r} has {size} values for {n} joints")
    limits = model.numeric_data[adr : adr + size].astype(np.float64)
    bad = ~(limits > 0)  # NaN and non-positive: a speed limit must be a positive number of rad/s
    if bad.any():
        j = int(np.argmax(bad))
        raise ModelFormatError(f"{path}: custom numeric {VELOCITY_LIMIT_NUMERIC!r}: joint {j}'s speed limit must be "
                               f"positive, got {limits[j]}")
    return limits
