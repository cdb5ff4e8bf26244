"""Full perception, Image buffer to the paper's feature, and its benchmark."""
from __future__ import annotations

import time
from typing import Any, Mapping

import numpy as np

from gpmpc_ros.perception.camera_model import CameraModel
from gpmpc_ros.perception.image import array_to_image, image_to_grey
from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners
from gpmpc_ros.perception.tags import TagDetector, TagFeature, tag_feature


def perceive(image: Mapping[str, Any], *, detector: TagDetector, camera: CameraModel,
             tag_id: int = -1) -> TagFeature | None:
    """The feature of the selected tag in an Image buffer, or None when it is not seen.

    Args:
        image: Image fields (`image.message_fields(msg)` or `image.array_to_image(pixels)`).
        detector, camera: as from the node's parameters and CameraInfo.
        tag_id: the tag to follow; < 0 follows the largest.
    """
    return tag_feature(detector.detect(image_to_grey(**image)), camera, tag_id=tag_id)


def benchmark_perception(*, n: int = 200, quad_decimate: float = 2.0, noise_std: float = 2.0,
                         seed: int = 0) -> dict[str, float]:
    """Time `perceive` on rendered 640x480 rgb8 images of a 0.16 m tag at 0.6-2 m.

    Returns:
        dict of median_ms and p95_ms per image, and found (fraction of images with a feature).
    """
    if n < 1:
        raise ValueError(f'n: must be >= 1, got {n}')
    renderer = TagRenderer(**PAPER_INTRINSICS, noise_std=noise_std, seed=seed)
    camera = CameraModel.pinhole(**PAPER_INTRINSICS)
    detector = TagDetector(quad_decimate=quad_decimate)
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(min(n, 20)):  # a few distinct frames, cycled: 200 rgb frames would be 180 MB
        depth = rng.uniform(0.6, 2.0)  # [m]
        # within the paper's experiment box (x in [-0.38, 0.58], y in [0, 0.26]), tag fully in view
        centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.2), 1.0]) * depth
        facing = np.array([rng.uniform(-0.3, 0.3), 0.0, -1.0])
        corners = tag_corners(centre, size=0.16, facing=facing, up=np.array([0.0, 1.0, 0.0]))
        images.append(array_to_image(renderer.render(corners)))
    elapsed_ms = np.empty(n)
    found = 0
    for k in range(n):
        start = time.perf_counter()
        feature = perceive(images[k % len(images)], detector=detector, camera=camera)
        elapsed_ms[k] = 1e3 * (time.perf_counter() - start)
        found += feature is not None
    return {'median_ms': float(np.median(elapsed_ms)), 'p95_ms': float(np.percentile(elapsed_ms, 95)),
            'found': found / n}
