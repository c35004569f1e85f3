"""`dmpc evaluate --video`: an MP4 of an episode from MuJoCo's offscreen renderer, the applied
forces drawn as red lines from the links' centres of mass (6 mm per N), the flange's reference as
a green dot.

Headless rendering needs EGL (Debian: libegl1, libegl-mesa0; `make video-deps`) or OSMesa, and
MUJOCO_GL set before mujoco is first imported (`ensure_gl`); the MP4 is written by imageio-ffmpeg
(the `video` extra), which ships its own ffmpeg.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from warp_dmpc.core.errors import DmpcError

FORCE_SCALE = 0.006  # m of line per N


def ensure_gl() -> None:
    """Choose a headless OpenGL backend unless the user chose one; only effective before mujoco's
    first import (the CLI calls it first)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def render_episode(robot, record: dict, path, fps: int = 30, size: tuple[int, int] = (640, 480),
                   distance: float | None = None) -> Path:
    """Write record's motion (q, wrench, flange_ref: an episode record) to an MP4 at `path`."""
    import mujoco  # here, not at the top: MUJOCO_GL must be set first (`ensure_gl`)

    try:
        import imageio_ffmpeg  # the optional `video` extra
    except ImportError:
        raise DmpcError("--video needs imageio-ffmpeg: pip install 'warp-dmpc[video]'") from None
    model = robot.mjmodel()
    data = mujoco.MjData(model)
    width, height = size
    model.vis.global_.offwidth, model.vis.global_.offheight = max(width, 640), max(height, 480)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as exc:  # no GL backend: name it on one line
        raise DmpcError(f"--video: MuJoCo cannot render offscreen ({str(exc).splitlines()[0]}); install EGL "
                        "(make video-deps) or set MUJOCO_GL=osmesa") from None
    camera = mujoco.MjvCamera()
    centre = 0.5 * record["flange_ref"].mean(0)  # between the base and the path: the whole arm in view
    camera.lookat[:] = centre
    camera.distance = distance or 2.2 * max(0.4, float(np.linalg.norm(record["flange_ref"].mean(0))))
    camera.azimuth, camera.elevation = 60.0, -15.0
    dt = float(record["t"][1] - record["t"][0]) if len(record["t"]) > 1 else 1.0
    step = max(1, int(round(1.0 / (fps * dt))))
    bodies = np.asarray(robot.link_body_ids)
    qpos = model.jnt_qposadr[model.body_jntadr[bodies]]  # each link's hinge, as the plant maps them
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, quality=7, macro_block_size=8)
    writer.send(None)
    try:
        for k in range(0, len(record["t"]), step):
            data.qpos[qpos] = record["q"][k]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera)
            scene = renderer.scene
            wrench = record["wrench"][k]
            for i in range(robot.n):
                force = wrench[i, :3]
                if np.linalg.norm(force) < 1e-6 or scene.ngeom >= scene.maxgeom:
                    continue
                start = data.xipos[bodies[i]]
                _arrow(mujoco, scene, start, start + FORCE_SCALE * force, (1.0, 0.2, 0.1, 1.0))
            if scene.ngeom < scene.maxgeom:
                _dot(mujoco, scene, record["flange_ref"][k], (0.1, 0.8, 0.2, 1.0))
            writer.send(np.ascontiguousarray(renderer.render()))
    finally:
        writer.close()
        renderer.close()
    return path


def _arrow(mujoco, scene, start, end, rgba) -> None:
    """The force as a glowing capsule from the centre of mass along it (MuJoCo's connector)."""
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.zeros(9),
                        np.asarray(rgba, dtype=np.float32))
    mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.01, np.asarray(start, float), np.asarray(end, float))
    geom.emission = 0.8  # lit from within: readable against the dark background
    scene.ngeom += 1


def _dot(mujoco, scene, pos, rgba) -> None:
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_SPHERE, np.full(3, 0.012), np.asarray(pos, float),
                        np.eye(3).ravel(), np.asarray(rgba, dtype=np.float32))
    geom.emission = 0.8
    scene.ngeom += 1
