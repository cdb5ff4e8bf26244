"""sensor_msgs/Image buffers <-> numpy arrays, without cv_bridge and without rclpy.

The functions take and return the message's fields (height, width, encoding, step, is_bigendian,
data), so a node passes `msg.height, ...` in and builds `Image(**fields)` from what comes out.
"""
from __future__ import annotations

import array
from typing import Any

import cv2
import numpy as np

from gpmpc_ros.core.checks import is_integer

# encoding -> (channels, dtype, cv2 conversion to grey or None when already grey)
ENCODINGS: dict[str, tuple[int, type, int | None]] = {
    'mono8': (1, np.uint8, None),
    'mono16': (1, np.uint16, None),
    'rgb8': (3, np.uint8, cv2.COLOR_RGB2GRAY),
    'bgr8': (3, np.uint8, cv2.COLOR_BGR2GRAY),
    'rgba8': (4, np.uint8, cv2.COLOR_RGBA2GRAY),
    'bgra8': (4, np.uint8, cv2.COLOR_BGRA2GRAY),
}


def _positive_int(name: str, value: Any) -> int:
    if not is_integer(value) or value <= 0:
        raise ValueError(f'image: {name} must be a positive integer, got {value!r}')
    return int(value)


def image_to_array(*, height: int, width: int, encoding: str, step: int,
                   data: bytes | bytearray | memoryview | array.array | np.ndarray,
                   is_bigendian: bool = False) -> np.ndarray:
    """Pixels of an Image buffer in its own channel order, row padding dropped.

    Args:
        height, width: image size [px].
        encoding: one of `ENCODINGS`.
        step: bytes per row, >= width * bytes per pixel (rows may be padded).
        data: the row-major buffer, exactly `step * height` bytes.
        is_bigendian: byte order of 16-bit encodings.

    Returns:
        (height, width) for mono encodings, else (height, width, channels); a read-only view of
        `data` when no byte swap is needed.

    Raises:
        ValueError: naming the field that is inconsistent.
    """
    height = _positive_int('height', height)
    width = _positive_int('width', width)
    step = _positive_int('step', step)
    if encoding not in ENCODINGS:
        raise ValueError(f'image: encoding {encoding!r} not supported (expected one of {", ".join(ENCODINGS)})')
    channels, dtype, _ = ENCODINGS[encoding]
    pixel_bytes = channels * np.dtype(dtype).itemsize
    if step < width * pixel_bytes:
        raise ValueError(f'image: step {step} < width*bytes_per_pixel {width * pixel_bytes} ({encoding})')
    try:
        buffer = np.frombuffer(memoryview(data).cast('B'), dtype=np.uint8)
    except TypeError as exc:
        raise ValueError(f'image: data must be a contiguous byte buffer, got {type(data).__name__}') from exc
    if buffer.size != step * height:
        raise ValueError(f'image: data has {buffer.size} bytes, expected step*height = {step * height}')
    rows = buffer.reshape(height, step)[:, :width * pixel_bytes]
    pixels = rows.view(np.dtype(dtype).newbyteorder('>' if is_bigendian else '<'))
    if not pixels.dtype.isnative:
        pixels = pixels.astype(pixels.dtype.newbyteorder('='))
    return pixels.reshape(height, width) if channels == 1 else pixels.reshape(height, width, channels)


def image_to_grey(*, height: int, width: int, encoding: str, step: int,
                  data: bytes | bytearray | memoryview | array.array | np.ndarray,
                  is_bigendian: bool = False) -> np.ndarray:
    """Grey (height, width) uint8 image of an Image buffer (arguments as `image_to_array`).

    Colour is weighted as ITU-R BT.601 luma (OpenCV's cvtColor); mono16 keeps its high byte.
    """
    pixels = image_to_array(height=height, width=width, encoding=encoding, step=step, data=data,
                            is_bigendian=is_bigendian)
    conversion = ENCODINGS[encoding][2]
    if conversion is not None:
        return cv2.cvtColor(pixels, conversion)
    if pixels.dtype != np.uint8:
        return (pixels >> 8).astype(np.uint8)
    return pixels


def array_to_image(pixels: np.ndarray, *, encoding: str | None = None) -> dict[str, Any]:
    """Image message fields of a (H, W) or (H, W, C) array, rows unpadded.

    Args:
        pixels: uint8 (or uint16 for mono16) pixels, already in `encoding`'s channel order.
        encoding: default mono8 / rgb8 / rgba8 by channel count (mono16 for a 2-D uint16 array).

    Returns:
        dict of height, width, encoding, is_bigendian, step, data; data is an `array.array('B')`,
        which the `data` setter of sensor_msgs' Image takes as it is (its constructor instead copies
        it element by element, 0.6 ms for 640x480 rgb8: assign data after constructing).
    """
    pixels = np.asarray(pixels)
    if pixels.ndim not in (2, 3) or 0 in pixels.shape:
        raise ValueError(f'pixels: expected a non-empty (H, W) or (H, W, C) array, got shape {pixels.shape}')
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    if encoding is None:
        by_channels = {1: 'mono16' if pixels.dtype == np.uint16 else 'mono8', 3: 'rgb8', 4: 'rgba8'}
        if channels not in by_channels:
            raise ValueError(f'pixels: {channels} channels has no default encoding')
        encoding = by_channels[channels]
    if encoding not in ENCODINGS:
        raise ValueError(f'encoding: {encoding!r} not supported (expected one of {", ".join(ENCODINGS)})')
    expected_channels, dtype, _ = ENCODINGS[encoding]
    if channels != expected_channels or pixels.dtype != dtype:
        raise ValueError(f'pixels: {encoding} needs {expected_channels} channel(s) of {np.dtype(dtype).name}, '
                         f'got shape {pixels.shape} of {pixels.dtype.name}')
    little_endian = np.ascontiguousarray(pixels, dtype=np.dtype(dtype).newbyteorder('<'))
    height, width = pixels.shape[:2]
    return {
        'height': height,
        'width': width,
        'encoding': encoding,
        'is_bigendian': False,
        'step': width * channels * little_endian.itemsize,
        'data': _byte_array(little_endian),
    }


def _byte_array(pixels: np.ndarray) -> array.array:
    # frombytes is a copy; array.array('B', buffer) converts element by element (0.67 ms against
    # 0.03 ms for 640x480 rgb8).
    data = array.array('B')
    data.frombytes(pixels.reshape(-1).view(np.uint8))
    return data


def message_fields(message: Any) -> dict[str, Any]:
    """The fields `image_to_array` takes, read from a sensor_msgs/Image (or any object with them)."""
    return {'height': message.height, 'width': message.width, 'encoding': message.encoding,
            'step': message.step, 'data': message.data, 'is_bigendian': bool(message.is_bigendian)}
