"""The last attachment is boundary: between cut neighbours it lies beside liver for under a
millimetre, and the twin's perception settings keep such a stretch (sim/executive_backend.py).

Twin seed 28, in a task run with one attachment left at the neck: the Scene's boundary ended
28 mm short of it, so no round could reach it and the dissection stalled at 91 %.
"""

from __future__ import annotations

import pytest

from perception.boundary import extract_boundary
from perception.service import PerceptionService
from sim.executive_backend import create
from skills.boundary_targets import min_distances


@pytest.mark.parametrize("seed", [28, 46])
def test_the_boundary_reaches_the_last_attachment(seed: int) -> None:
    backend = create({"cloud": "depth"}, seed)
    try:
        world = backend.twin.world
        last = len(world.anatomy.boundary) - 1
        for k in range(last):
            if world.attached[k]:
                world._cut(k, world.data.xpos[world.vertex_bodies[world.anatomy.boundary[k]]])
        world.step(1.0)  # the bed shows, the sac settles; the service captures a new frame
        service = backend.perception
        assert isinstance(service, PerceptionService)
        scene = service.latest()
        assert scene is not None
        assert scene.stamp >= 1.0
        vertex = backend.twin.camera.to_camera(
            world.data.xpos[world.vertex_bodies[[world.anatomy.boundary[last]]]])
        assert scene.boundary_points.shape[0] >= 5
        assert float(min_distances(vertex, scene.boundary_points)[0]) <= 0.0015
        params = service.pipeline.boundary_params
        assert params.min_attached_run == pytest.approx(0.0005)
        if seed == 28:
            # Since only convex corners end the interface, the stretch beside liver there
            # is no longer cut at the concave turn next to it, and is over 3 mm long.
            return
        # With the 3 mm minimum run of the code's defaults the stretch is dropped as free edge.
        strict = extract_boundary(
            scene.masks["gallbladder"], scene.masks["liver"], scene.masks.get("liver_bed"),
            scene.cloud, params.model_copy(update={"min_attached_run": 0.003}),
            instruments=scene.instrument_mask)
        assert strict.boundary_points.shape[0] == 0 or float(
            min_distances(vertex, strict.boundary_points)[0]) > 0.005
    finally:
        backend.close()
