"""Software rendering of a robot (its collision geometry and boxes, matplotlib), no OpenGL.

    python -m robot.render --robot poppy_humanoid --out docs/poppy_standing.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from robot import RobotModel, load_robot
from robot.cli import add_robot_argument

_LIGHT = np.array([0.4, -0.5, 0.8]) / np.linalg.norm([0.4, -0.5, 0.8])


def _mesh(kind: str, data) -> trimesh.Trimesh:
    if kind == "box":
        return trimesh.creation.box(extents=data)
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=data)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=data[0], height=data[1], sections=24)
    return data


def draw_robot(ax, robot: RobotModel, q: np.ndarray | None = None, boxes: bool = False,
               alpha: float = 0.9, points: bool = False) -> None:
    """Draw the robot's collision geometry at controlled-joint angles `q (n,)` (default:
    standing) on a matplotlib 3-D axis, in the world frame; with `boxes`, the checked boxes as
    wireframes (red for moving links, grey for the others); with `points`, the config's hand
    points (left red, right blue) and spine point (black) as dots."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    poses = robot.link_poses(q)
    for link, items in robot.collision.items():
        moving = link in robot.moving_links
        rgba = np.array([0.25, 0.45, 0.85] if moving else [0.72, 0.72, 0.76])
        for kind, T_link_geom, data in items:
            mesh = _mesh(kind, data).copy()
            if len(mesh.faces) > 4000:  # keep the drawing light
                mesh = mesh.convex_hull
            mesh.apply_transform(poses[link] @ T_link_geom)
            shade = 0.55 + 0.45 * np.clip(mesh.face_normals @ _LIGHT, 0, 1)
            ax.add_collection3d(Poly3DCollection(
                mesh.vertices[mesh.faces], facecolors=np.clip(rgba[None] * shade[:, None], 0, 1),
                edgecolor="none", alpha=alpha))
    if boxes:
        edges = [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6),
                 (5, 7), (6, 7)]
        for link, box in robot.boxes.items():
            c = box.corners() @ poses[link][:3, :3].T + poses[link][:3, 3]
            color = "tab:red" if link in robot.moving_links else "0.45"
            ax.add_collection3d(Line3DCollection([(c[a], c[b]) for a, b in edges],
                                                 colors=color, linewidths=0.6))
    poly = np.vstack([robot.support_polygon, robot.support_polygon[:1]])
    ax.plot(poly[:, 0], poly[:, 1], np.zeros(len(poly)), color="tab:green", linewidth=1.2)
    if points:  # after the view is set: projected to 2-D, so that no surface hides them
        from matplotlib.lines import Line2D
        from mpl_toolkits.mplot3d import proj3d

        for point, color in ((robot.hands[0], "red"), (robot.hands[1], "blue"),
                             (robot.spine, "black")):
            u, v, _ = proj3d.proj_transform(*robot.point_world(point, poses), ax.get_proj())
            ax.add_artist(Line2D([u], [v], marker="o", markersize=7, color=color,
                                 markeredgecolor="white", linestyle="", zorder=1e6,
                                 transform=ax.transData))


def render_png(path: Path | str, robot: RobotModel, q: np.ndarray | None = None,
               title: str = "", boxes: bool = False) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    poses = robot.link_poses(q)
    tops = [(poses[k][:3, :3] @ b.corners().T).T + poses[k][:3, 3] for k, b in robot.boxes.items()]
    pts = np.concatenate(tops)
    height = float(pts[:, 2].max())
    half = 0.5 * max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1])), 0.6 * height)
    fig = plt.figure(figsize=(8, 5))
    for k, (elev, azim) in enumerate(((12, -60), (8, 0))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_zlim(0.0, height * 1.05)
        ax.set_box_aspect((2 * half, 2 * half, height * 1.05))
        ax.view_init(elev=elev, azim=azim)
        draw_robot(ax, robot, q, boxes=boxes, points=True)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
    fig.suptitle(title or f"{robot.name}, standing pose ({height:.2f} m, {robot.total_mass:.2f} kg)"
                 + (": collision boxes" if boxes else ""))
    fig.text(0.5, 0.01, "hand points: left red, right blue; spine point: black", ha="center",
             fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render a robot to a PNG (software).")
    parser.add_argument("--out", type=Path, default=Path("docs/robot_standing.png"))
    parser.add_argument("--boxes", action="store_true", help="draw the collision boxes too")
    add_robot_argument(parser)
    args = parser.parse_args(argv)
    print(f"wrote {render_png(args.out, load_robot(args.robot), boxes=args.boxes)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
