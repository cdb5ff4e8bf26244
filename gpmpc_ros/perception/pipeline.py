"""Full perception, Image buffer to the paper's feature."""
from __future__ import annotations

from typing import Any, Mapping

from gpmpc_ros.perception.camera_model import CameraModel
from gpmpc_ros.perception.image import image_to_grey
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
