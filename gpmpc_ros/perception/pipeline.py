"""Full perception, Image buffer to the paper's feature, and its benchmark."""
from __future__ import annotations

import time
from typing import Any, Mapping

import numpy as np

from gpmpc_ros.perception.camera_model import CameraModel
from gpmpc_ros.perception.image import array_to_image, image_to_grey
from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners
from gpmpc_ros.perception.tags import TagDetector, TagFeature, TagTracker, tag_feature


def perceive(image: Mapping[str, Any], *, detector: TagDetector | TagTracker, camera: CameraModel,
             tag_id: int = -1, image_size: tuple[int, int] | None = None) -> TagFeature | None:
    """The feature of the selected tag in an Image buffer, or None when it is not seen.

    Args:
        image: Image fields (`image.message_fields(msg)` or `image.array_to_image(pixels)`).
        detector, camera: as from the node's parameters and CameraInfo; a `TagTracker` searches
            near the last detection first.
        tag_id: the tag to follow; < 0 follows the largest.
        image_size: (width, height) [px] of the CameraInfo that `camera` comes from; None = not checked.

    Raises:
        ValueError: the image is not `image_size` (its K is in another image's pixels: a 320x240 frame
            with a 640x480 K gave (0.518, 0.236) for (0.500, 0.070)), or as `image_to_grey`, `tag_feature`.
    """
    if image_size is not None and (image['width'], image['height']) != tuple(image_size):
        raise ValueError(f'image is {image["width"]}x{image["height"]} px, its camera_info '
                         f'{image_size[0]}x{image_size[1]}')
    return tag_feature(detector.detect(image_to_grey(**image)), camera, tag_id=tag_id)


def benchmark_perception(*, n: int = 200, quad_decimate: float = 2.0, noise_std: float = 2.0, track: bool = False,
                         seed: int = 0) -> dict[str, float]:
    """Time `perceive` on rendered 640x480 rgb8 images of a 0.16 m tag at 0.6-2 m.

    Args:
        track: a `TagTracker` on frames of a tag drifting slowly across the view (as a servoing
            camera sees it), instead of a `TagDetector` on unrelated frames.

    Returns:
        dict of median_ms and p95_ms per image, and found (fraction of images with a feature).
    """
    if n < 1:
        raise ValueError(f'n: must be >= 1, got {n}')
    renderer = TagRenderer(**PAPER_INTRINSICS, noise_std=noise_std, seed=seed)
    camera = CameraModel.pinhole(**PAPER_INTRINSICS)
    detector = TagDetector(quad_decimate=quad_decimate)
    rng = np.random.default_rng(seed)
    frames = min(n, 20)  # a few distinct frames, cycled: 200 rgb frames would be 180 MB
    if track:
        # forth and back along a path within the box, so the cycled sequence stays continuous
        s = np.concatenate([np.linspace(0.0, 1.0, frames // 2), np.linspace(1.0, 0.0, frames - frames // 2)])
        depth = 1.2 - 0.4 * s                                                      # [m]
        centres = np.stack([0.2 - 0.3 * s, 0.05 + 0.1 * s, np.ones_like(s)], axis=1) * depth[:, None]
        facings = [np.array([0.2 * (1.0 - v), 0.0, -1.0]) for v in s]
    else:
        depth = rng.uniform(0.6, 2.0, frames)  # [m]
        # within the paper's experiment box (x in [-0.38, 0.58], y in [0, 0.26]), tag fully in view
        centres = np.stack([rng.uniform(-0.3, 0.3, frames), rng.uniform(0.0, 0.2, frames),
                            np.ones(frames)], axis=1) * depth[:, None]
        facings = [np.array([rng.uniform(-0.3, 0.3), 0.0, -1.0]) for _ in range(frames)]
    images = [array_to_image(renderer.render(tag_corners(centre, size=0.16, facing=facing,
                                                         up=np.array([0.0, 1.0, 0.0]))))
              for centre, facing in zip(centres, facings)]
    search = TagTracker(detector) if track else detector
    elapsed_ms = np.empty(n)
    found = 0
    for k in range(n):
        start = time.perf_counter()
        feature = perceive(images[k % len(images)], detector=search, camera=camera)
        elapsed_ms[k] = 1e3 * (time.perf_counter() - start)
        found += feature is not None
    return {'median_ms': float(np.median(elapsed_ms)), 'p95_ms': float(np.percentile(elapsed_ms, 95)),
            'found': found / n}
