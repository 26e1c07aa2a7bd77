"""The paper's training figures for a run directory (and the evaluation's success curves).

    python -m kin_train.plots runs/<name>        # writes fig4_reward.png, fig5_error.png
    python -m kin_train.plots runs/s0 runs/s1 runs/s2 --out runs/sweep   # over seeds

Over several runs (seeds), Fig. 4 is as the paper draws it: the mean over seeds of each seed's
average reward per episode (sliding window), with the 95% confidence interval of that mean
over seeds (Student's t); Fig. 5 the same for each hand's final error.

Fig. 4: average reward per episode vs episode, with a 95% confidence band (mean ± 1.96
standard errors over a sliding window of episodes). Fig. 5: left (red) and right (blue) hand
final error vs episode (sliding-window mean).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np


def _read_episodes(run_dir: Path) -> dict[str, np.ndarray]:
    path = run_dir / "episodes.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {run_dir} a training run folder?")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} has no finished episodes yet")
    cols = {}
    for key in ("episode", "avg_reward", "err_left_mm", "err_right_mm", "wall_s"):
        cols[key] = np.array([float(r[key]) for r in rows])
    cols["success"] = np.array([r["success"] == "True" for r in rows], dtype=float)
    return cols


def window_stats(x: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Sliding-window mean and standard error (trailing window, shorter at the start)."""
    c1 = np.cumsum(np.insert(x, 0, 0.0))
    c2 = np.cumsum(np.insert(x * x, 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    n = idx - lo
    mean = (c1[idx] - c1[lo]) / n
    var = np.maximum((c2[idx] - c2[lo]) / n - mean**2, 0.0)
    return mean, np.sqrt(var / np.maximum(n - 1, 1))


def plot_run(run_dir: Path | str, window: int | None = None) -> list[Path]:
    """Write Fig. 4 and Fig. 5 for the run; returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    ep = _read_episodes(run_dir)
    n = len(ep["episode"])
    window = window or max(10, n // 100)
    x = ep["episode"]
    out = []

    mean, se = window_stats(ep["avg_reward"], window)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(x, mean, color="C0", lw=1.5, label=f"average reward ({window}-episode window)")
    ax.fill_between(x, mean - 1.96 * se, mean + 1.96 * se, color="C0", alpha=0.25,
                    label="95% confidence interval")
    out.append(_finish_fig4(fig, ax, run_dir.name, run_dir / "fig4_reward.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    for key, color, label in (("err_left_mm", "red", "left hand"),
                              ("err_right_mm", "blue", "right hand")):
        m, _ = window_stats(ep[key], window)
        ax.plot(x, m, color=color, lw=1.5, label=f"{label} (mean)")
        stride = max(1, n // 400)
        med = np.array([np.median(ep[key][max(0, i - window):i + 1]) for i in range(0, n, stride)])
        ax.plot(x[::stride], med, color=color, lw=1, ls="--", label=f"{label} (median)")
    out.append(_finish_fig5(fig, ax, run_dir.name, run_dir / "fig5_error.png"))
    if (run_dir / "validation.csv").is_file():
        out.append(plot_validation(run_dir))
    return out


def seed_band(curves: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds and its 95% confidence interval (Student's t, n - 1 degrees of
    freedom) of per-seed curves, over the episodes every seed has (the shortest)."""
    from scipy import stats

    n = min(len(c) for c in curves)
    y = np.stack([c[:n] for c in curves])
    mean = y.mean(0)
    if len(curves) < 2:
        return mean, mean, mean
    half = stats.t.ppf(0.975, len(curves) - 1) * y.std(0, ddof=1) / np.sqrt(len(curves))
    return mean, mean - half, mean + half


def plot_seeds(run_dirs: list[Path | str], out_dir: Path | str, window: int | None = None
               ) -> list[Path]:
    """Fig. 4 (average reward per episode) and Fig. 5 (per-hand final error) over the seeds'
    run folders, each a mean over seeds with its 95% band (`seed_band`), into `out_dir` as
    fig4_reward_seeds.png and fig5_error_seeds.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [_read_episodes(Path(d)) for d in run_dirs]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = min(len(r["episode"]) for r in runs)
    window = window or max(10, n // 100)
    x = np.arange(1, n + 1)
    label = f"{len(runs)} seeds, {window}-episode window"
    out = []
    fig, ax = plt.subplots(figsize=(7, 4))
    mean, lo, hi = seed_band([window_stats(r["avg_reward"], window)[0] for r in runs])
    ax.plot(x, mean, color="C0", lw=1.5, label=f"average reward, mean over {label}")
    ax.fill_between(x, lo, hi, color="C0", alpha=0.25, label="95% confidence interval (seeds)")
    out.append(_finish_fig4(fig, ax, out_dir.name, out_dir / "fig4_reward_seeds.png",
                            legend_size=8))
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, color, hand in (("err_left_mm", "red", "left hand"),
                             ("err_right_mm", "blue", "right hand")):
        mean, lo, hi = seed_band([window_stats(r[key], window)[0] for r in runs])
        ax.plot(x, mean, color=color, lw=1.5, label=f"{hand} (mean over seeds)")
        ax.fill_between(x, np.maximum(lo, 1e-1), hi, color=color, alpha=0.2)
    out.append(_finish_fig5(fig, ax, f"{out_dir.name}, {label}", out_dir / "fig5_error_seeds.png"))
    return out


def _finish_fig4(fig, ax, name: str, path: Path, legend_size: float | None = None) -> Path:
    """Fig. 4's axes (average reward per step against episodes), saved to `path`."""
    import matplotlib.pyplot as plt

    ax.set_xlabel("episode")
    ax.set_ylabel("average reward per step")
    ax.set_title(f"Fig. 4 — average reward ({name})")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=legend_size)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _finish_fig5(fig, ax, name: str, path: Path) -> Path:
    """Fig. 5's axes (log final error in mm against episodes, the 1 cm line), saved to `path`."""
    import matplotlib.pyplot as plt

    ax.set_yscale("log")
    ax.axhline(10.0, color="k", lw=0.8, ls=":", label="1 cm tolerance")
    ax.set_xlabel("episode")
    ax.set_ylabel("final error (mm)")
    ax.set_title(f"Fig. 5 — final hand errors ({name})")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_validation(run_dir: Path) -> Path:
    """Held-out validation success against updates (`validation.csv`), the best marked."""
    import matplotlib.pyplot as plt

    with open(run_dir / "validation.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{run_dir / 'validation.csv'} has no rows")
    for r in rows:  # logs from before the weight average have no weights column
        r["weights"] = r.get("weights") or "live"
    fig, ax = plt.subplots(figsize=(7, 4))
    weights = list(dict.fromkeys(r["weights"] for r in rows))
    for wi, w in enumerate(weights):
        sel = [r for r in rows if r["weights"] == w]
        upd = np.array([int(r["updates"]) for r in sel])
        for ki, (key, label) in enumerate((("success_1cm", "within 1 cm"),
                                           ("success_2cm", "within 2 cm"))):
            y = 100 * np.array([float(r[key]) for r in sel])
            ax.plot(upd, y, "-" if wi == 0 else "--", color=f"C{2 * wi + ki}", lw=1.5,
                    marker=".", label=f"{w} weights: {label}, clean path")
    b = max(rows, key=lambda r: float(r["success_1cm"]))
    ax.scatter([int(b["updates"])], [100 * float(b["success_1cm"])], s=80, facecolors="none",
               edgecolors="k", zorder=3,
               label=f"kept policy ({b['weights']}, update {b['updates']})")
    ax.set_xlabel("update")
    ax.set_ylabel("validation success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"Held-out validation ({run_dir.name})")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = run_dir / "validation.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def success_curve(dist_final: np.ndarray, violated: np.ndarray, tolerances: np.ndarray
                  ) -> np.ndarray:
    """Fraction of pairs solved at each tolerance (m): both hands within it at the end
    (`dist_final (N, 2)`, m) and no violation on the path (`violated (N,)` bool)."""
    worst = np.asarray(dist_final).max(axis=1)
    ok = ~np.asarray(violated, dtype=bool)
    return ((worst[None, :] < np.asarray(tolerances)[:, None]) & ok[None, :]).mean(axis=1)


def plot_success_vs_tolerance(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path,
                              title: str = "") -> Path:
    """One line per solver: `success_curve` from 0.01 mm to 30 cm (log scale), the 1 mm and
    1 cm tolerances marked. `curves`: solver -> (dist_final (N, 2), violated (N,))."""
    import matplotlib.pyplot as plt

    tol = np.logspace(-5, np.log10(0.3), 200)
    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    for i, (solver, (dist, violated)) in enumerate(curves.items()):
        ax.semilogx(tol * 1e3, 100 * success_curve(dist, violated, tol), lw=1.6,
                    color=f"C{i}", ls="-" if i % 2 == 0 else "--", label=solver)
    for t in (1.0, 10.0):
        ax.axvline(t, color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("tolerance: larger hand error at the end (mm)")
    ax.set_ylabel("pairs solved with a clean path (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title or "Success against tolerance")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Plot the paper's Fig. 4-5 for a run folder "
                                                 "(or over several: seeds, with --out).")
    parser.add_argument("run_dir", type=Path, nargs="+")
    parser.add_argument("--window", type=int, default=None, help="episodes per window")
    parser.add_argument("--out", type=Path, default=None,
                        help="with several run folders: where the seeds' figures go")
    args = parser.parse_args(argv)
    try:
        if len(args.run_dir) > 1:
            if args.out is None:
                parser.exit(2, "error: several run folders need --out DIR\n")
            paths = plot_seeds(args.run_dir, args.out, args.window)
        else:
            paths = plot_run(args.run_dir[0], args.window)
        for p in paths:
            print(f"wrote {p}")
    except (FileNotFoundError, ValueError) as exc:
        parser.exit(2, f"error: {exc}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
