"""perception_node: the AprilTag's centre and corners in the paper's normalised image coordinates."""
from __future__ import annotations

from typing import Any

from geometry_msgs.msg import Point32, PointStamped, PolygonStamped
from rclpy.exceptions import InvalidParameterValueException
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image

from gpmpc_ros.io.messages import header_time
from gpmpc_ros.io.parameters import PERCEPTION, tag_id_spec
from gpmpc_ros.nodes.common import SENSOR_QOS, STATE_PUB_QOS, WARN_PERIOD_S, GpmpcNode, run
from gpmpc_ros.perception.camera_model import CameraModel, camera_info_fields
from gpmpc_ros.perception.image import message_fields
from gpmpc_ros.perception.pipeline import perceive
from gpmpc_ros.perception.tags import TagDetector, finder

#: Images: best effort and only the newest. With the sensor-data depth of 5, a detector that fell
#: behind worked through up to five old frames, adding ~5 frame periods of latency.
IMAGE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)


class PerceptionNode(GpmpcNode):
    """Subscribes `camera/color/image_raw`, `camera/color/camera_info`; publishes `gpmpc/feature`, `gpmpc/corners`.

    The feature (PointStamped: x = x_i, y = y_i, x left and y up, DESIGN.md §2) carries the image's
    header, so downstream the stamp is the time the frame was taken. No tag, no message.
    """

    def __init__(self, **kwargs: Any) -> None:
        """kwargs: rclpy Node options (context, parameter_overrides), for tests."""
        super().__init__('perception_node', **kwargs)
        family, decimate, threads = (self.declare(PERCEPTION[name])
                                     for name in ('family', 'quad_decimate', 'nthreads'))
        detector = TagDetector(family=family, nthreads=threads, quad_decimate=decimate)
        try:   # the range follows the family: tag16h5 has 30 ids, tagStandard41h12 2115
            self._tag_id = self.declare(tag_id_spec(family, detector.id_count))
        except InvalidParameterValueException:   # rclpy's message names neither the family nor why
            last_id = detector.id_count - 1
            raise ValueError(f'parameter tag_id out of range: {family} has ids 0 to {last_id}, expected an integer '
                             f'in [-1, {last_id}] (-1 = the largest tag)') from None
        margin = self.declare(PERCEPTION['roi_margin'])
        self._detector = finder(detector, tag_id=self._tag_id, roi_margin=margin)
        self._camera: CameraModel | None = None
        self._image_size: tuple[int, int] | None = None   # (width, height) [px] of the camera_info's images
        self._info_key: tuple | None = None
        self._frame_size: tuple[int, int] | None = None   # (width, height) [px] of the last image
        self._feature_pub = self.create_publisher(PointStamped, 'gpmpc/feature', STATE_PUB_QOS)
        self._corners_pub = self.create_publisher(PolygonStamped, 'gpmpc/corners', STATE_PUB_QOS)
        self.create_subscription(CameraInfo, 'camera/color/camera_info', self._on_info, SENSOR_QOS)
        self.create_subscription(Image, 'camera/color/image_raw', self._on_image, IMAGE_QOS)

    def _on_info(self, msg: CameraInfo) -> None:
        fields = camera_info_fields(msg)
        key = tuple(fields.values())
        if key == self._info_key:
            return
        try:
            self._camera = CameraModel.from_camera_info(**fields)
        except ValueError as exc:
            self.get_logger().warning(f'camera_info skipped: {exc}', throttle_duration_sec=WARN_PERIOD_S)
            return
        self._image_size = self._camera.image_size   # the binned roi: K is in full-resolution pixels
        self._info_key = key

    def _on_image(self, msg: Image) -> None:
        size = (msg.width, msg.height)
        if self._frame_size not in (None, size):   # the tracker searches this frame whole (`TagTracker.detect`)
            self.get_logger().warning(f'image size changed from {self._frame_size[0]}x{self._frame_size[1]} to '
                                      f'{size[0]}x{size[1]} px: the tag search starts again on the whole frame',
                                      throttle_duration_sec=WARN_PERIOD_S)
        self._frame_size = size
        if self._camera is None:
            self.get_logger().warning('image skipped: no valid camera_info yet', throttle_duration_sec=WARN_PERIOD_S)
            return
        try:
            header_time(msg)   # a zero stamp cannot be matched with the heading and odometry (replay refuses it too)
            found = perceive(message_fields(msg), detector=self._detector, camera=self._camera,
                             tag_id=self._tag_id, image_size=self._image_size)
        except ValueError as exc:
            self.get_logger().warning(f'image skipped: {exc}', throttle_duration_sec=WARN_PERIOD_S)
            return
        if found is None:
            self.get_logger().info(f'tag {self._tag_id} not in view', throttle_duration_sec=WARN_PERIOD_S)
            return
        feature = PointStamped(header=msg.header)
        feature.point.x, feature.point.y = (float(v) for v in found.feature)
        self._feature_pub.publish(feature)
        corners = PolygonStamped(header=msg.header)
        corners.polygon.points = [Point32(x=float(x), y=float(y)) for x, y in found.corners]
        self._corners_pub.publish(corners)


def main(args: list[str] | None = None) -> int:
    """Console script `perception_node`."""
    return run(PerceptionNode, args)
