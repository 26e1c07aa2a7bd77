"""Per-pair records and the summary of a transfer test (dynamic vs kinematic, same pairs)."""

from __future__ import annotations

import numpy as np

from dyn_test.episode import EpisodeResult


def _stats_mm(x: np.ndarray) -> dict[str, float | None]:
    x = np.asarray(x, dtype=float) * 1000.0
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "median": None, "p95": None}
    return {"mean": float(x.mean()), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95))}


def _first_reach(dist: np.ndarray, tol: float) -> int | None:
    """First step at which both hands are within tolerance (dist (T+1, 2))."""
    hit = np.flatnonzero((dist < tol).all(-1))
    return int(hit[0]) if hit.size else None


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def kinematic_records(traj, tolerance: float) -> list[dict]:
    """Per-pair records of a kinematic `Trajectory` (kin_train.rollout). A step with a
    non-finite configuration, hand distance or ZMP margin counts as unstable and collided
    (NaN comparisons are false: such a path would otherwise look clean)."""
    dist = traj.dist.double().numpy()  # (T+1, N, 2)
    margin = traj.margin.double().numpy()
    bad = ~np.isfinite(dist).all(-1) | ~np.isfinite(margin) | \
        ~np.isfinite(traj.q.double().numpy()).all(-1)  # (T+1, N)
    unstable = traj.unstable.numpy() | bad
    collided = traj.collided.numpy() | bad
    out = []
    for i in range(dist.shape[1]):
        final = dist[-1, i]
        reached = bool((final < tolerance).all())
        out.append({
            "success": reached and not unstable[:, i].any() and not collided[:, i].any(),
            "final_error_mm": [float(e * 1000) if np.isfinite(e) else None for e in final],
            "unstable_any": bool(unstable[:, i].any()),
            "collided_any": bool(collided[:, i].any()),
            "non_finite": bool(bad[:, i].any()),
            "min_zmp_margin_m": _finite(margin[:, i].min()),
            "steps_to_reach": _first_reach(dist[:, i], tolerance),
        })
    return out


def dynamic_record(r: EpisodeResult, wall_s: float,
                   commanded_margin: np.ndarray | None = None) -> dict:
    """Per-pair record of one dynamic episode. `commanded_margin (T+1,)`: the margin of the
    ZMP that the commanded motion demands on a rigid stance (dyn_test.analysis)."""
    rec = {
        "success": r.success,
        "failure": r.failure,
        "final_error_mm": [float(e * 1000) if np.isfinite(e) else None for e in r.final_error],
        "fell": r.fell,
        "fall_step": r.fall_step,
        "diverged": r.diverged,
        "divergence": r.divergence,
        "steps": r.steps,
        "unstable_any": bool(r.unstable.any()),
        "unstable_steps": int(r.unstable.sum()),
        "collided_any": bool(r.collided.any()),
        "collision_pairs": [list(p) for p in r.collision_pairs],
        "max_collision_depth_mm": float(r.collision_depth.max() * 1000) if r.steps >= 0 and len(
            r.collision_depth) else 0.0,
        "non_sole_floor_contacts": int(r.non_sole_floor.sum()) if len(r.non_sole_floor) else 0,
        "unchecked_overlap_steps": int((r.unchecked_overlap > 0).sum()),
        "max_unchecked_overlap_mm": float(r.unchecked_overlap.max() * 1000)
        if len(r.unchecked_overlap) else 0.0,
        "unchecked_overlap_pairs": [list(p) for p in r.unchecked_pairs],
        "min_cop_margin_m": _finite(r.cop_margin.min()) if len(r.cop_margin) else None,
        "max_foot_slip_mm": float(r.slip.max() * 1000) if len(r.slip) else None,
        "max_base_tilt_rad": float(r.base_tilt.max()) if len(r.base_tilt) else None,
        "min_base_height_m": float(r.base_height.min()) if len(r.base_height) else None,
        "steps_to_reach": _first_reach(r.dist, r.tolerance) if len(r.dist) else None,
        "wall_s": wall_s,
    }
    if commanded_margin is not None and len(commanded_margin):
        low = commanded_margin < r.unstable_threshold
        rec["min_commanded_zmp_margin_m"] = float(commanded_margin.min())
        rec["commanded_unstable_steps"] = int(low.sum())
        # of the steps measured unstable, how many the commanded motion already demanded
        rec["unstable_steps_demanded"] = int((low[: len(r.unstable)] & r.unstable).sum())
        rec["instability_source"] = (
            "" if not r.unstable.any() else
            "commanded motion" if rec["unstable_steps_demanded"] else "robot response")
    return rec


def summarise(dyn: list[dict], kin: list[dict]) -> dict:
    """Top-level metrics over the pairs (dynamic and kinematic side by side)."""
    n = len(dyn)
    d_ok = np.array([r["success"] for r in dyn])
    k_ok = np.array([r["success"] for r in kin])

    def errors(records, hand=None):
        rows = [[np.nan if e is None else e / 1000 for e in r["final_error_mm"]]
                for r in records]
        a = np.array(rows, dtype=float)
        return a.reshape(-1) if hand is None else a[:, hand]

    def side(records, dynamic: bool) -> dict:
        out = {
            "success_rate": float(np.mean([r["success"] for r in records])),
            "final_error_mm": {"both_hands": _stats_mm(errors(records)),
                               "left": _stats_mm(errors(records, 0)),
                               "right": _stats_mm(errors(records, 1))},
            "unstable_fraction": float(np.mean([r["unstable_any"] for r in records])),
            "self_collision_fraction": float(np.mean([r["collided_any"] for r in records])),
            "steps_to_reach_median": _median([r["steps_to_reach"] for r in records]),
        }
        key = "min_cop_margin_m" if dynamic else "min_zmp_margin_m"
        margins = [r[key] for r in records if r[key] is not None]
        out[key] = {"min": float(np.min(margins)) if margins else None,
                    "median": float(np.median(margins)) if margins else None}
        if dynamic:
            slips = [r["max_foot_slip_mm"] for r in records if r["max_foot_slip_mm"] is not None]
            out.update({
                "fall_fraction": float(np.mean([r["fell"] for r in records])),
                "diverged_fraction": float(np.mean([r["diverged"] for r in records])),
                "foot_slip_mm": {"median": float(np.median(slips)) if slips else None,
                                 "max": float(np.max(slips)) if slips else None},
                "episodes_with_unchecked_overlaps": int(sum(r["unchecked_overlap_steps"] > 0
                                                            for r in records)),
                "failures": _counts([r["failure"] for r in records if r["failure"]]),
                "instability_source": _counts([r.get("instability_source", "")
                                               for r in records if r.get("instability_source")]),
            })
            if any("governor_slowed_steps" in r for r in records):  # the ZMP governor was on
                slowed = [r.get("governor_slowed_steps", 0) for r in records]
                short = [r.get("governor_short_steps", 0) for r in records]
                out["governor"] = {"episodes_slowed": int(sum(x > 0 for x in slowed)),
                                   "slowed_steps": int(sum(slowed)),
                                   "max_slowed_steps": int(max(slowed)),
                                   "short_steps": int(sum(short))}
        return out

    k_rate = float(k_ok.mean())
    d_rate = float(d_ok.mean())
    return {
        "pairs": n,
        "dynamic_success_rate": d_rate,
        "kinematic_success_rate": k_rate,
        "transfer_ratio": d_rate / k_rate if k_rate > 0 else None,
        "falls": int(sum(r["fell"] for r in dyn)),
        "diverged": int(sum(r["diverged"] for r in dyn)),
        "both_succeeded": int((d_ok & k_ok).sum()),
        "kinematic_only": int((~d_ok & k_ok).sum()),
        "dynamic_only": int((d_ok & ~k_ok).sum()),
        "dynamic": side(dyn, True),
        "kinematic": side(kin, False),
        "gap": {  # the pairs that succeed kinematically but fail under dynamics, by reason
            "failures": _counts([d["failure"] for d, k in zip(dyn, kin, strict=True)
                                 if k["success"] and not d["success"]]),
            "instability_source": _counts([d.get("instability_source", "") for d, k in
                                           zip(dyn, kin, strict=True) if k["success"]
                                           and not d["success"] and d.get("instability_source")]),
        },
    }


def _median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def _counts(xs: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for x in xs:
        out[x] = out.get(x, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def table(summary: dict) -> str:
    """A plain-text side-by-side table of the summary."""
    d, k = summary["dynamic"], summary["kinematic"]

    def f(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    rows = [
        ("success rate", f(k["success_rate"] * 100, "{:.1f} %"), f(d["success_rate"] * 100,
                                                                   "{:.1f} %")),
        ("final error median (mm)", f(k["final_error_mm"]["both_hands"]["median"]),
         f(d["final_error_mm"]["both_hands"]["median"])),
        ("final error mean (mm)", f(k["final_error_mm"]["both_hands"]["mean"]),
         f(d["final_error_mm"]["both_hands"]["mean"])),
        ("final error p95 (mm)", f(k["final_error_mm"]["both_hands"]["p95"]),
         f(d["final_error_mm"]["both_hands"]["p95"])),
        ("any step unstable", f(k["unstable_fraction"] * 100, "{:.1f} %"),
         f(d["unstable_fraction"] * 100, "{:.1f} %")),
        ("any self-collision", f(k["self_collision_fraction"] * 100, "{:.1f} %"),
         f(d["self_collision_fraction"] * 100, "{:.1f} %")),
        ("min ZMP / CoP margin, median (mm)", f(_mm(k["min_zmp_margin_m"]["median"])),
         f(_mm(d["min_cop_margin_m"]["median"]))),
        ("steps to reach, median", f(k["steps_to_reach_median"], "{:.0f}"),
         f(d["steps_to_reach_median"], "{:.0f}")),
        ("falls", "-", str(summary["falls"])),
        ("diverged", "-", str(summary["diverged"])),
        ("foot slip max (mm)", "-", f(d["foot_slip_mm"]["max"])),
        ("unchecked pairs' meshes overlapping (episodes, not judged)", "-",
         str(d["episodes_with_unchecked_overlaps"])),
    ]
    if "governor" in d:
        g = d["governor"]
        rows.append(("episodes slowed by the governor", "-",
                     f"{g['episodes_slowed']} ({g['slowed_steps']} steps)"))
    w0 = max(len(r[0]) for r in rows)
    lines = [f"{'':{w0}}  {'kinematic':>12}  {'dynamic':>12}"]
    lines += [f"{a:{w0}}  {b:>12}  {c:>12}" for a, b, c in rows]
    ratio = summary["transfer_ratio"]
    lines.append(f"transfer ratio (dynamic / kinematic success): {f(ratio, '{:.2f}')}")
    lines.append(f"dynamic failures: {d['failures'] or 'none'}")
    gap = summary.get("gap", {})
    lines.append(f"kinematic successes lost under dynamics: {gap.get('failures') or 'none'}; "
                 f"instability from: {gap.get('instability_source') or '-'}")
    return "\n".join(lines)


def _mm(x):
    return None if x is None else x * 1000
