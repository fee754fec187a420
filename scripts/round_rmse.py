"""What a round's boundary RMSE is made of: roughness in each view, or a boundary that moved
(docs/status.md, thirteenth session: builtin seed 30's first round pools 4.2 mm, its Scenes
0.5 mm each, and the attached vertices stay within 0.12 mm: the freed edge springs back toward
the forceps as attachments are cut, and is still seen beside the liver).

Runs the main tree on one seed as the CLI does (`--config config/run.yaml --autonomy full`) up
to T1, keeps every new Scene's boundary points with the twin's remaining attachment curve, and
prints per round (a pass of the repeat, as `metrics.json` counts them):

- `pooled`: the paper's RMSE, every boundary point of the round about one spline (`rmse_mm`);
- `per Scene`: the median of each Scene's own RMSE (`scene_rmse_mm`);
- `2 s`: the median over 2-second windows (the boundary's drift within seconds);
- `attached`: the twin's remaining attachment vertices pooled over the round, the same way (how
  far the boundary that still holds moved); and the attachments holding at its start and end.
  Read it with care: with ten or fewer vertices the smoothing spline does not follow the
  interface's bow, and a set of vertices that stays put reads about 0.7 mm (builtin 204, round
  1: 0.69-0.72 mm in every single Scene); `-` below 8 points.
- `near`: the pooled RMSE of only the points within 4 mm of the twin's remaining attachment
  curve, and the share of points that lie so near: what the boundary seen elsewhere (freed
  edge beside plain liver, a far piece of contact) adds to `pooled`.
- `map`: the pooled RMSE of only the points the dissection map still counts attached
  (`skills.dissection_map.remaining` with the main tree's default `dissected: {}`: within 3 mm
  of where the boundary was mapped attached, further than 1 mm from where energy went), and
  their share: the boundary `follow_boundary` chooses its targets from.
- `smoothed`: pooled / per-Scene RMSE with each Scene's boundary depth replaced by the median
  depth of its 11 neighbours along the boundary (each point kept on its own pixel's ray), and
  `map smoothed` the same for the map's points: how much of the figure is depth scatter along
  the contour (the sac rises steeply from its edge, so a pixel's shift of the mask's edge moves
  the depth). A measurement only; perception does not smooth.

With `--cut` only the Scenes that arrived while a skill that requests energy ran count (the
metrics' `cut_rmse_mm`). With `--trace` it also prints, every 10th Scene, the mean across-axis
offset of the seen boundary in six slices along the round's axis (mm): a slice that jumps is
the boundary seen somewhere else.

    .venv/bin/python scripts/round_rmse.py --seed 30 --perception builtin --to 181 [--cut] [--trace]
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from main_tree_session import each_new_scene, main_tree_session, run_probed, session_arguments

from executive.metrics import spline_rmse
from executive.session import Session
from perception.scene import Scene
from skills.dissection_map import DissectedParams, dissection_of, remaining_mask

FloatArray = npt.NDArray[np.float64]


@dataclass
class Seen:
    t: float
    round: int
    points: FloatArray
    attached_points: FloatArray
    attached: int
    cutting: bool
    mapped: npt.NDArray[np.bool_]  # which of `points` the dissection map counts attached


#: half-width, in boundary points, of the depth median of the `smoothed` columns
DEPTH_WINDOW = 5


def _depth_smoothed(points: FloatArray) -> FloatArray:
    """``points`` (ordered along the boundary, camera frame) with each depth the median of
    its ±:data:`DEPTH_WINDOW` neighbours', along its own ray from the camera."""
    z = points[:, 2]
    median = np.array([np.median(z[max(0, i - DEPTH_WINDOW):i + DEPTH_WINDOW + 1])
                       for i in range(len(z))])
    out: FloatArray = points / z[:, None] * median[:, None]
    return out


def _pooled_and_per_scene(sets: list[FloatArray]) -> str:
    pooled = spline_rmse(np.concatenate(sets)) if sets else None
    per_scene = [v for v in map(spline_rmse, sets) if v is not None]
    return f"{_mm(pooled)}/{_mm(float(np.median(per_scene)) if per_scene else None)}"


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value * 1e3:.2f}"


def _windows(rows: list[Seen], width: float) -> list[float]:
    start, end = rows[0].t, rows[-1].t
    out = []
    for t0 in np.arange(start, end + 1e-9, width):
        chunk = [r.points for r in rows if t0 <= r.t < t0 + width]
        value = spline_rmse(np.concatenate(chunk)) if chunk else None
        if value is not None:
            out.append(value)
    return out


#: a seen boundary point within this of the twin's remaining attachment curve is "near" it
NEAR = 0.004


def _near_truth(row: Seen) -> FloatArray:
    """The row's boundary points within :data:`NEAR` of its attachment curve (densified
    between consecutive attached vertices)."""
    curve = row.attached_points
    if len(curve) == 0:
        return np.zeros((0, 3))
    if len(curve) > 1:
        curve = np.concatenate([np.linspace(a, b, 20) for a, b in itertools.pairwise(curve)])
    distance = np.min(np.linalg.norm(row.points[:, None] - curve[None], axis=2), axis=1)
    near: FloatArray = row.points[distance < NEAR]
    return near


def _trace(rows: list[Seen]) -> None:
    pooled = np.concatenate([r.points for r in rows])
    centre = pooled.mean(axis=0)
    _, _, vt = np.linalg.svd(pooled - centre, full_matrices=False)
    along = (pooled - centre) @ vt[0]
    edges = np.linspace(along.min(), along.max(), 7)
    for r in rows[::10]:
        local = (r.points - centre) @ vt.T
        slices = np.digitize(local[:, 0], edges)
        cells = []
        for k in range(1, 7):
            inside = slices == k
            cells.append(f"{local[inside, 1].mean() * 1e3:6.1f}" if inside.sum() > 3
                         else "     -")
        print(f"    t {r.t:6.1f} attached {r.attached:2d} points {len(r.points):4d} "
              + " ".join(cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    session_arguments(parser, start=False)
    parser.add_argument("--trace", action="store_true", help="across-axis offsets per Scene")
    parser.add_argument("--cut", action="store_true",
                        help="only the Scenes that arrived while energy was requested")
    args = parser.parse_args()

    session = main_tree_session(args.seed, args.perception, args.t1)
    truth = session.runtime.extras["ground_truth"]
    seen: list[Seen] = []

    def probe(session: Session, scene: Scene, now: float) -> None:
        rounds = session.metrics.rounds
        if not rounds or rounds[-1].end is not None or not scene.has_boundary:
            return
        seen.append(Seen(now, rounds[-1].index, np.array(scene.boundary_points, dtype=float),
                         np.asarray(truth.boundary(), dtype=float),
                         int(np.count_nonzero(truth.attached)), session.metrics._cutting(),
                         remaining_mask(scene.boundary_points, dissection_of(session.runtime),
                                        DissectedParams())))

    run_probed(session, each_new_scene(0.0, probe), args.t1)
    if args.cut:
        seen = [r for r in seen if r.cutting]
    print("round  t from-to      Scenes  pooled  per Scene  2 s   attached (mm)  holding  "
          "near (mm, share)  map (mm, share)  smoothed  map smoothed")
    for index in sorted({r.round for r in seen}):
        rows = [r for r in seen if r.round == index]
        near = [_near_truth(r) for r in rows]
        total = max(1, sum(len(r.points) for r in rows))
        share = sum(len(n) for n in near) / total
        mapped = [r.points[r.mapped] for r in rows]
        smoothed = [_depth_smoothed(r.points) for r in rows]
        smoothed_mapped = [p[r.mapped] for p, r in zip(smoothed, rows, strict=True)
                           if r.mapped.any()]
        mapped_share = sum(len(m) for m in mapped) / total
        per_scene = [v for v in map(spline_rmse, (r.points for r in rows)) if v is not None]
        held = [r.attached_points for r in rows if len(r.attached_points) >= 3]
        windows = _windows(rows, 2.0)
        print(f"{index:5d}  {rows[0].t:6.1f}-{rows[-1].t:6.1f}  {len(rows):6d}  "
              f"{_mm(spline_rmse(np.concatenate([r.points for r in rows]))):>6}  "
              f"{_mm(float(np.median(per_scene)) if per_scene else None):>9}  "
              f"{_mm(float(np.median(windows)) if windows else None):>4}  "
              f"{_mm(spline_rmse(np.concatenate(held)) if held else None):>13}  "
              f"{rows[0].attached}→{rows[-1].attached}  "
              f"{_mm(spline_rmse(np.concatenate(near)) if near else None):>8} {share:.2f}  "
              f"{_mm(spline_rmse(np.concatenate(mapped)) if mapped else None):>8} "
              f"{mapped_share:.2f}  "
              f"{_pooled_and_per_scene(smoothed):>9}  "
              f"{_pooled_and_per_scene(smoothed_mapped):>9}")
        if args.trace:
            _trace(rows)


if __name__ == "__main__":
    main()
