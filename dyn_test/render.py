"""Snapshots (start, middle, end of an episode, as in the paper's Fig. 6) and videos.

Frames come from MuJoCo's offscreen renderer (`mujoco.Renderer`, through the backend chosen
in `dyn_test/__init__.py`: EGL or OSMesa) when one works, else from a plain matplotlib
drawing of the scene's boxes, spheres and goal markers. A missing renderer never fails a run:
`render_frame` falls back, and the writers catch what remains and report it.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from dyn_test.scene import CAMERA, GOAL_SITES  # noqa: E402

_BOX_FACES = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]


class FrameRenderer:
    """Renders MuJoCo states of one model to RGB arrays (H, W, 3) uint8."""

    def __init__(self, model: mujoco.MjModel, width: int = 480, height: int = 360,
                 backend: str = "auto"):
        self.model, self.width, self.height = model, width, height
        self.data = mujoco.MjData(model)
        self._gl = None
        self.backend = "matplotlib"
        if backend in ("auto", "mujoco"):
            try:
                self._gl = mujoco.Renderer(model, height=height, width=width)
                self.backend = "mujoco"
            except Exception as exc:  # no GL context on this machine
                if backend == "mujoco":
                    raise
                self.reason = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        if self._gl is not None:
            try:
                self._gl.close()
            except Exception:
                pass
            self._gl = None

    def render(self, qpos: np.ndarray, goals: np.ndarray | None = None) -> np.ndarray:
        d = self.data
        d.qpos[:] = qpos
        if goals is not None:
            self.model.site_pos[[self.model.site(n).id for n in GOAL_SITES]] = goals
        mujoco.mj_forward(self.model, d)
        if self._gl is not None:
            try:
                self._gl.update_scene(d, camera=CAMERA)
                return self._gl.render().copy()
            except Exception as exc:
                self.reason = f"{type(exc).__name__}: {exc}"
                self.close()
                self.backend = "matplotlib"
        return draw_matplotlib(self.model, d, self.width, self.height)


def draw_matplotlib(model: mujoco.MjModel, data: mujoco.MjData, width: int = 480,
                    height: int = 360) -> np.ndarray:
    """Software drawing of the robot's geoms and the goal sites (no OpenGL needed)."""
    fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_subplot(projection="3d")
    polys, colours = [], []
    for g in range(model.ngeom):
        kind = model.geom_type[g]
        pos, R = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
        rgba = model.geom_rgba[g]
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            h = model.geom_size[g]
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
            world = (corners * h) @ R.T + pos
            for face in _BOX_FACES:
                polys.append(world[face])
                colours.append(rgba)
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            ax.scatter(*pos, s=20, color=rgba[:3])
    ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolors=(0, 0, 0, 0.25),
                                         linewidths=0.3))
    for name in GOAL_SITES:
        s = model.site(name)
        ax.scatter(*data.site_xpos[s.id], s=60, color=model.site_rgba[s.id][:3],
                   depthshade=False, marker="o")
    floor = np.array([[-0.35, -0.35, 0], [0.35, -0.35, 0], [0.35, 0.35, 0], [-0.35, 0.35, 0]])
    ax.add_collection3d(Poly3DCollection([floor], facecolors=(0.8, 0.82, 0.85, 0.5)))
    ax.set_xlim(-0.35, 0.35)
    ax.set_ylim(-0.35, 0.35)
    ax.set_zlim(0.0, 0.85)
    ax.set_box_aspect((0.7, 0.7, 0.85))
    ax.view_init(elev=18, azim=-40)
    ax.set_axis_off()
    fig.subplots_adjust(0, 0, 1, 1)
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def save_snapshots(path: Path | str, renderer: FrameRenderer, qpos: np.ndarray,
                   goals: np.ndarray, title: str = "") -> Path:
    """One PNG with three panels: the start, middle and end of an episode (`qpos (T+1, nq)`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    picks = [0, len(qpos) // 2, len(qpos) - 1]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=100)
    for ax, k, label in zip(axes, picks, ("start", "middle", "end"), strict=True):
        ax.imshow(renderer.render(qpos[k], goals))
        ax.set_title(f"{label} (step {k})", fontsize=10)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def save_video(path: Path | str, renderer: FrameRenderer, qpos: np.ndarray, goals: np.ndarray,
               fps: int = 20) -> Path:
    """An MP4 of the episode when ffmpeg is available, else an animated GIF (Pillow). Returns
    the path written (its suffix tells which)."""
    from matplotlib import animation

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [renderer.render(q, goals) for q in qpos]
    fig = plt.figure(figsize=(renderer.width / 100, renderer.height / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    image = ax.imshow(frames[0])

    def update(i):
        image.set_data(frames[i])
        return (image,)

    anim = animation.FuncAnimation(fig, update, frames=len(frames), blit=True)
    try:
        if animation.writers.is_available("ffmpeg"):
            path = path.with_suffix(".mp4")
            anim.save(path, writer=animation.FFMpegWriter(fps=fps))
        else:
            path = path.with_suffix(".gif")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                anim.save(path, writer=animation.PillowWriter(fps=fps))
    finally:
        plt.close(fig)
    return path
