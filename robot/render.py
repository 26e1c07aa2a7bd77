"""Software rendering of the robot (yourdfpy scene + matplotlib), no OpenGL needed.

    python -m robot.render --out docs/robot_standing.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import robot


def draw_robot(ax, cfg: dict[str, float] | None = None, alpha: float = 0.9) -> None:
    """Draw the robot's visual geometry at joint configuration `cfg` (default: standing) on a
    matplotlib 3-D axis, in the world frame (pelvis at robot.BASE_POSITION_STANDING)."""
    import yourdfpy
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    urdf = yourdfpy.URDF.load(str(robot.URDF_PATH), build_scene_graph=True, load_meshes=True)
    urdf.update_cfg({**robot.STANDING_POSE, **(cfg or {})})
    scene = urdf.scene
    offset = np.array(robot.BASE_POSITION_STANDING)
    light = np.array([0.4, -0.5, 0.8]) / np.linalg.norm([0.4, -0.5, 0.8])
    for name, geom in scene.geometry.items():
        T, _ = scene.graph.get(next(n for n in scene.graph.nodes_geometry
                                    if scene.graph[n][1] == name))
        mesh = geom.copy()
        mesh.apply_transform(T)
        tris = mesh.vertices[mesh.faces] + offset
        rgba = np.array(mesh.visual.face_colors[0], dtype=float) / 255.0
        shade = 0.55 + 0.45 * np.clip(mesh.face_normals @ light, 0, 1)
        colors = np.clip(rgba[None, :3] * shade[:, None], 0, 1)
        ax.add_collection3d(Poly3DCollection(tris, facecolors=colors, edgecolor="none",
                                             alpha=alpha))


def render_png(path: Path | str, cfg: dict[str, float] | None = None, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(8, 5))
    for k, (elev, azim) in enumerate(((12, -60), (8, 0))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        draw_robot(ax, cfg)
        ax.set_xlim(-0.3, 0.3)
        ax.set_ylim(-0.3, 0.3)
        ax.set_zlim(0.0, 0.9)
        ax.set_box_aspect((0.6, 0.6, 0.9))
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
    fig.suptitle(title or "27-DoF humanoid, standing pose (0.84 m, "
                 f"{robot.TOTAL_MASS:.2f} kg)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render the robot to a PNG (software).")
    parser.add_argument("--out", type=Path, default=Path("docs/robot_standing.png"))
    args = parser.parse_args(argv)
    print(f"wrote {render_png(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
