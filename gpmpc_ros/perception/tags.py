"""AprilTag detection (pupil-apriltags) and the paper's image feature of the detected tag."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pupil_apriltags

from gpmpc_ros.core.checks import is_integer, is_real
from gpmpc_ros.perception.camera_model import CameraModel

# The AprilTag library puts pixel centres at +0.5 (the top-left pixel spans [0, 1]); OpenCV and
# CameraInfo's K put them at integers (AprilRobotics/apriltag#121, and test_render measures it).
APRILTAG_PIXEL_OFFSET = 0.5  # [px], subtract to get OpenCV pixel coordinates
# The library segfaults on images whose shorter side is at most 2 * quad_decimate px (measured by
# test_fuzz_nodes); far below the ~10 px a tag needs, so smaller images are simply tagless.
MIN_SIDE_PER_DECIMATE = 4  # [px]


@dataclass(frozen=True)
class Detections:
    """The tags found in one image, as parallel arrays in the detector's order.

    Pixel coordinates are the AprilTag library's (see `APRILTAG_PIXEL_OFFSET`), as upstream reports
    them; the corners wrap counter-clockwise around the tag, starting at its bottom-left corner
    when the tag is upright.
    """

    ids: np.ndarray               # (n,) tag ids
    corners: np.ndarray           # (n, 4, 2) [px]
    centers: np.ndarray           # (n, 2) [px], the image of the tag centre under its homography
    decision_margins: np.ndarray  # (n,) decoder confidence

    def __len__(self) -> int:
        return len(self.ids)


class TagDetector:
    """pupil_apriltags.Detector returning `Detections` of plain arrays."""

    def __init__(self, *, family: str = 'tag36h11', nthreads: int = 1, quad_decimate: float = 2.0,
                 quad_sigma: float = 0.0, refine_edges: bool = True, decode_sharpening: float = 0.25) -> None:
        """Options and defaults as the AprilTag library's.

        `quad_decimate` 2 finds the quads on a half-size image (about 5 ms instead of 25 ms at
        640x480) and `refine_edges` then fits the edges on the full image; small or far tags need 1.
        """
        if nthreads < 1:
            raise ValueError(f'nthreads: must be >= 1, got {nthreads}')
        if not 1.0 <= quad_decimate < math.inf:   # NaN too: the library took it as 1, inf found nothing
            raise ValueError(f'quad_decimate: must be a finite number >= 1, got {quad_decimate}')
        if quad_sigma < 0.0:
            raise ValueError(f'quad_sigma: must be >= 0, got {quad_sigma}')
        try:
            self._detector = pupil_apriltags.Detector(
                families=family, nthreads=nthreads, quad_decimate=quad_decimate, quad_sigma=quad_sigma,
                refine_edges=int(refine_edges), decode_sharpening=decode_sharpening)
        except Exception as exc:  # the binding raises a bare RuntimeError for an unknown family
            # its message ends in a newline: one line, as every start-up error
            raise ValueError(f'family: {family!r} not available in pupil_apriltags ({str(exc).strip()})') from exc
        self.family, self.quad_decimate = family, quad_decimate
        self._min_side = MIN_SIDE_PER_DECIMATE * quad_decimate
        # ids 0 to id_count - 1 (of the largest, for several families): tag36h11 587, tag16h5 30,
        # tagStandard41h12 2115, ...; read from the library's own family tables
        self.id_count = max(int(f.contents.ncodes) for f in self._detector.tag_families.values())

    def __del__(self) -> None:
        # pupil-apriltags 1.0.4 frees the tag families before the detector that still points into
        # them, an intermittent segfault at exit (pupil-labs/apriltags#46; 1 in ~6 runs of
        # test_replay here): free them in the library's own order, then disarm the binding's __del__.
        detector = getattr(self, '_detector', None)
        if detector is None or getattr(detector, 'tag_detector_ptr', None) is None:
            return
        detector.libc.apriltag_detector_destroy.restype = None
        detector.libc.apriltag_detector_destroy(detector.tag_detector_ptr)
        for family, tag_family in detector.tag_families.items():
            destroy = getattr(detector.libc, f'{family}_destroy')
            destroy.restype = None
            destroy(tag_family)
        detector.tag_detector_ptr = None

    def detect(self, grey: np.ndarray) -> Detections:
        """Tags in a grey (H, W) uint8 image; none in one too small to hold a tag."""
        grey = np.asarray(grey)
        if grey.ndim != 2 or grey.dtype != np.uint8 or 0 in grey.shape:
            raise ValueError(f'grey: expected a non-empty (H, W) uint8 image, got shape {grey.shape} '
                             f'of {grey.dtype.name}')
        found = [] if min(grey.shape) < self._min_side else self._detector.detect(np.ascontiguousarray(grey))
        return Detections(
            ids=np.array([d.tag_id for d in found], dtype=int),
            corners=np.array([d.corners for d in found], dtype=float).reshape(-1, 4, 2),
            centers=np.array([d.center for d in found], dtype=float).reshape(-1, 2),
            decision_margins=np.array([d.decision_margin for d in found], dtype=float),
        )


class TagTracker:
    """A `TagDetector` that searches a window around where the followed tag was last seen first.

    The window is the tag's bounding box grown by `margin` times its larger side on every side; a
    0.16 m tag at 1 m covers ~100 px of a 640x480 frame, so the window is about a tenth of the frame
    and detection time falls with it. When the tag is not in the window, the whole frame is searched.
    Other tags outside the window go unseen while the followed one is tracked.
    """

    def __init__(self, detector: TagDetector, *, tag_id: int = -1, margin: float = 0.5) -> None:
        """Args: detector: the detector; tag_id: as `select_tag`'s; margin: > 0, in tag sizes."""
        if not margin > 0.0:
            raise ValueError(f'margin: must be > 0, got {margin}')
        self._detector, self._tag_id, self._margin = detector, tag_id, margin
        # The window's corner on the grid of the detector's decimation, so the window samples the
        # same pixels as the whole frame would.
        self._grid = 2 * int(np.ceil(detector.quad_decimate))
        self._window: tuple[int, int, int, int] | None = None   # rows r0:r1, columns c0:c1
        self._shape: tuple[int, ...] = ()   # (H, W) [px] of the image the window was found in

    @property
    def window(self) -> tuple[int, int, int, int] | None:
        """Rows r0:r1 and columns c0:c1 searched first in the next image of this one's size; None: the whole image."""
        return self._window

    def detect(self, grey: np.ndarray) -> Detections:
        """Tags in a grey (H, W) uint8 image: those in the window if the followed tag is among them.

        An image of another size than the last is searched whole: a 1280x720 frame's window cut out of the
        640x480 frames after it was empty, an error each, for good.
        """
        if self._window is not None and np.shape(grey) == self._shape:
            r0, r1, c0, c1 = self._window
            found = _shifted(self._detector.detect(grey[r0:r1, c0:c1]), np.array([c0, r0], dtype=float))
            if self._follow(found, np.shape(grey)):
                return found
        found = self._detector.detect(grey)
        self._follow(found, np.shape(grey))
        return found

    def _follow(self, found: Detections, shape: tuple[int, ...]) -> bool:
        """Move the window onto the followed tag in `found`; False (and no window) if it is not there."""
        index = select_tag(found, tag_id=self._tag_id)
        if index is None:
            self._window = None
            return False
        corners = found.corners[index]
        grow = self._margin * float(np.max(np.ptp(corners, axis=0)))
        (c0, r0), (c1, r1) = corners.min(axis=0) - grow, corners.max(axis=0) + grow
        g = self._grid
        r0, c0 = (max(0, int(v) // g * g) for v in (r0, c0))
        r1, c1 = min(shape[0], int(np.ceil(r1))), min(shape[1], int(np.ceil(c1)))
        self._window, self._shape = (r0, r1, c0, c1), shape
        return True


def finder(detector: TagDetector, *, tag_id: int, roi_margin: float) -> TagDetector | TagTracker:
    """What perception searches with: a `TagTracker` with `roi_margin`, or the detector alone for 0.

    Raises:
        ValueError: naming `tag_id` (not an id of the detector's family, nor -1, which follows the largest
            tag) or `roi_margin` (negative).
    """
    if not is_integer(tag_id) or not -1 <= tag_id < detector.id_count:
        raise ValueError(f'tag_id: {detector.family} has ids 0 to {detector.id_count - 1}, expected an integer '
                         f'in [-1, {detector.id_count - 1}] (-1 = the largest tag), got {tag_id!r}')
    if not is_real(roi_margin) or not roi_margin >= 0.0:
        raise ValueError(f'roi_margin: must be >= 0 (0 = the whole frame every time), got {roi_margin!r}')
    return TagTracker(detector, tag_id=tag_id, margin=roi_margin) if roi_margin > 0.0 else detector


def _shifted(found: Detections, offset: np.ndarray) -> Detections:
    """`found` with its pixel coordinates moved by `offset` (x, y) [px]."""
    return Detections(ids=found.ids, corners=found.corners + offset, centers=found.centers + offset,
                      decision_margins=found.decision_margins)


@dataclass(frozen=True)
class TagFeature:
    """The paper's feature of one tag: its centre and corners in normalised coordinates."""

    tag_id: int
    feature: np.ndarray        # (2,) normalised (x_i, y_i), x left, y up (DESIGN.md §2)
    corners: np.ndarray        # (4, 2) normalised, in the detector's corner order
    pixel_corners: np.ndarray  # (4, 2) [px] as detected (AprilTag convention, distorted)


def quad_area(corners: np.ndarray) -> np.ndarray:
    """Area [px²] of (..., 4, 2) quadrilaterals (shoelace formula)."""
    x, y = corners[..., 0], corners[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1))


def quad_centre(corners: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals of (..., 4, 2) quadrilaterals.

    Under a pinhole projection this is exactly the image of a square's centre, whereas the mean of
    the corners is pulled towards the nearer side of a tilted tag.
    """
    h = np.concatenate([corners, np.ones(corners.shape[:-1] + (1,))], axis=-1)
    diagonal_02 = np.cross(h[..., 0, :], h[..., 2, :])
    diagonal_13 = np.cross(h[..., 1, :], h[..., 3, :])
    meet = np.cross(diagonal_02, diagonal_13)
    return meet[..., :2] / meet[..., 2:3]


def select_tag(detections: Detections, *, tag_id: int = -1) -> int | None:
    """Index of the largest detection with `tag_id` (any id if `tag_id` < 0), or None."""
    candidates = np.flatnonzero(detections.ids == tag_id) if tag_id >= 0 else np.arange(len(detections))
    if candidates.size == 0:
        return None
    return int(candidates[np.argmax(quad_area(detections.corners[candidates]))])


def tag_feature(detections: Detections, camera: CameraModel, *, tag_id: int = -1) -> TagFeature | None:
    """The feature of the selected tag (`select_tag`), or None if it was not detected.

    The corners are undistorted first and the centre is their diagonals' intersection: the
    detector's own centre is the homography centre of the *distorted* corners, which is off by the
    lens distortion across the tag.

    Raises:
        ValueError: the camera model maps the corners to non-finite coordinates (extreme K or D).
    """
    index = select_tag(detections, tag_id=tag_id)
    if index is None:
        return None
    pixel_corners = detections.corners[index]
    with np.errstate(all='ignore'):
        corners = camera.to_normalised(pixel_corners - APRILTAG_PIXEL_OFFSET)
        centre = quad_centre(corners)
    if not (np.all(np.isfinite(corners)) and np.all(np.isfinite(centre))):
        raise ValueError(f'camera_info: K {camera.K.ravel().tolist()}, D {camera.D.tolist()} give non-finite '
                         f'normalised coordinates')
    return TagFeature(tag_id=int(detections.ids[index]), feature=centre, corners=corners,
                      pixel_corners=pixel_corners)
