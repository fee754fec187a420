"""Which attachments still hold when a twin run of the main tree ends, and what perception saw.

For the failure the fifth evaluation found most often (docs/status.md, class (b)): the run
ends with attachments holding that the Scene does not show as boundary. This runs the main
tree on one seed in the twin, then prints each attachment that still holds (firm or not, its
distance to the forceps' jaws and to the hook, and to the last Scene's nearest boundary point)
and writes ``OUT/attachments_left.png``: the left image, liver bed tinted, each attachment
marked (red: holds, green: cut) and the last Scene's boundary points in purple.

    .venv/bin/python scripts/attachments_left.py --seed 81 --perception oracle \\
        --max-duration 180 --out /tmp/left81

The run is the CLI's (`surgex run trees/cholecystectomy_dissection.yaml --config
config/run.yaml --autonomy full`), so the same seed and commit give the same run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from main_tree_session import main_tree_session

from skills.dissection_map import DissectedParams, dissection_of, look_up, uncut_mask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--perception", default="oracle", choices=("oracle", "builtin"))
    parser.add_argument("--max-duration", type=float, default=600.0, help="twin seconds")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()

    session = main_tree_session(args.seed, args.perception, args.max_duration, args.out)
    # The runner and then the picture, before the session closes the twin (and its renderer).
    session.runner.run(max_duration=session.config.max_duration)
    twin = session.backend.twin  # type: ignore[attr-defined]
    world, camera, truth = twin.world, twin.camera, twin.ground_truth
    scene = session.runtime.scene
    boundary = (np.zeros((0, 3)) if scene is None else
                np.asarray(scene.boundary_points, dtype=np.float64).reshape(-1, 3))
    boundary = boundary[np.all(np.isfinite(boundary), axis=1)]
    world_to_camera = camera.pose_world.inverse()
    attachments = world.attachment_locations()
    jaws = world.fbf.true_pose_world.position
    hook = world.pch.true_pose_world.position
    firm = world.anatomy.firm
    held = np.flatnonzero(truth.attached)

    # The dissection map as the tree's `separated` reads it (its default parameters): where the
    # boundary was attached and energy has not been, and what the last Scene shows there.
    dissection = dissection_of(session.runtime)
    map_params = DissectedParams()
    uncut = (np.zeros((0, 3)) if dissection is None else
             dissection.attached[uncut_mask(dissection, map_params)])
    view = (None if dissection is None or scene is None else
            look_up(scene, dissection, map_params))

    frame = camera.capture(depth=False, labels=True, keypoints=False)
    image = cv2.cvtColor(np.ascontiguousarray(frame.left), cv2.COLOR_RGB2BGR)
    bed = frame.labels == 3
    image[bed] = (0.5 * image[bed] + np.array([0, 60, 120])).astype(np.uint8)
    pixels = np.asarray(camera.project(boundary)).reshape(-1, 2) if boundary.shape[0] else []
    for u, v in pixels:
        cv2.circle(image, (round(u), round(v)), 1, (160, 40, 160), -1)
    for u, v in (np.asarray(camera.project(uncut)).reshape(-1, 2) if uncut.shape[0] else []):
        cv2.circle(image, (round(u), round(v)), 1, (255, 255, 0), -1)  # cyan: uncut map
    for k, location in enumerate(attachments):
        u, v = np.asarray(camera.project(world_to_camera.apply(location))).reshape(-1)[:2]
        colour = (0, 0, 255) if truth.attached[k] else (0, 200, 0)
        cv2.circle(image, (round(u), round(v)), 4, colour, -1)
        cv2.putText(image, str(k), (round(u) + 5, round(v)), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    colour, 1)
    args.out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out / "attachments_left.png"), image)

    print(f"t = {session.runtime.clock.now():.1f} s, grasped vertices "
          f"{truth.grasped_vertices}, {boundary.shape[0]} boundary points in the last Scene")
    for k in held:
        in_camera = world_to_camera.apply(attachments[k])
        nearest = (float(np.min(np.linalg.norm(boundary - in_camera, axis=1))) * 1e3
                   if boundary.shape[0] else float("nan"))
        print(f"attachment {k} of {len(firm)} holds ({'firm' if firm[k] else 'link'}): "
              f"{np.linalg.norm(attachments[k] - jaws) * 1e3:.1f} mm from the jaws, "
              f"{np.linalg.norm(attachments[k] - hook) * 1e3:.1f} mm from the hook, "
              f"{nearest:.1f} mm from the nearest boundary point, "
              f"{_nearest_mm(uncut, in_camera):.1f} mm from the nearest uncut map point")
    if dissection is not None:
        print(f"map: {dissection.attached.shape[0]} attached points, {uncut.shape[0]} uncut, "
              f"{dissection.cut.shape[0]} trace points")
        if view is not None:
            seen = view.uncut & ~view.hidden
            print(f"last Scene at the uncut map points: {int((seen & view.tissue).sum())} under "
                  f"gallbladder, {int((seen & ~view.tissue).sum())} bare, "
                  f"{int((view.uncut & view.hidden).sum())} hidden; {view.remaining} boundary "
                  f"points may still be attached, {view.in_place} where the boundary was")
        held_camera = world_to_camera.apply(attachments[held]) if held.size else np.zeros((0, 3))
        far = [_nearest_mm(held_camera, q) for q in uncut]
        if far:
            print(f"uncut map points to the nearest holding attachment: median "
                  f"{np.median(far):.1f} mm, max {np.max(far):.1f} mm")
    if not held.size:
        print("every attachment is cut")
    session._close()
    print(f"outcome: {session.summary['outcome']}: {session.summary.get('reason', '')}")


def _nearest_mm(points: np.ndarray, point: np.ndarray) -> float:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not points.shape[0]:
        return float("nan")
    return float(np.min(np.linalg.norm(points - np.asarray(point).reshape(1, 3), axis=1))) * 1e3


if __name__ == "__main__":
    main()
