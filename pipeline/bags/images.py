"""Image and camera_info messages as the images stage takes them.

`image_array` turns a sensor_msgs/Image (mono8, mono16, bgr8, rgb8, bgra8, rgba8 and their
8UC1/8UC3/16UC1 aliases, either byte order) or a sensor_msgs/CompressedImage (JPEG, PNG, TIFF,
BMP bytes) into the array pipeline.images.detect reads: grey (h, w) or BGR (h, w, 3), 8 or 16 bit,
decoded as stored.  A topic in an encoding handeye does not read is refused naming the topic
(exit 2); one damaged frame becomes that frame's Reason.  `camera_model` turns CameraInfo into the
project's CameraModel (pixels; ROS's plumb_bob, rational_polynomial and equidistant models).
"""

from __future__ import annotations

import numpy as np

from pipeline.bags.reader import COMPRESSED, IMAGE
from pipeline.core.errors import InputError
from pipeline.core.reasons import Reason
from pipeline.images.camera import CameraModel
from pipeline.images.imagefile import decode_image

# encoding -> (channels, dtype, channel order to BGR: None keeps, else a cv2 conversion name)
_ENCODINGS = {
    "mono8": (1, np.uint8, None), "8uc1": (1, np.uint8, None),
    "mono16": (1, np.uint16, None), "16uc1": (1, np.uint16, None),
    "bgr8": (3, np.uint8, None), "8uc3": (3, np.uint8, None), "rgb8": (3, np.uint8, "COLOR_RGB2BGR"),
    "bgra8": (4, np.uint8, None), "8uc4": (4, np.uint8, None), "rgba8": (4, np.uint8, "COLOR_RGBA2BGRA"),
    "bgr16": (3, np.uint16, None), "rgb16": (3, np.uint16, "COLOR_RGB2BGR"),
}
ENCODINGS = tuple(k for k in _ENCODINGS if not k[0].isdigit())


def _raw(msg, topic: str):
    import cv2

    enc = str(msg.encoding).lower()
    if enc not in _ENCODINGS:
        raise InputError(f"topic '{topic}': image encoding '{msg.encoding}' is not one handeye "
                         f"reads (expected {', '.join(ENCODINGS)})", field="image_topic")
    ch, dtype, conv = _ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if h <= 0 or w <= 0 or step < w * ch * item or data.size < h * step:
        return None, Reason("unreadable", f"image message of {data.size} bytes does not hold "
                                          f"{h} rows of {step} bytes ({w} px, {enc})")
    rows = data[:h * step].reshape(h, step)[:, :w * ch * item]
    arr = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian
                                                                       else "<"))
    arr = arr.astype(dtype, copy=False).reshape((h, w) if ch == 1 else (h, w, ch))
    if conv is not None:
        arr = cv2.cvtColor(arr, getattr(cv2, conv))
    return arr, None


def _compressed(msg, topic: str):

    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise InputError(f"topic '{topic}': compressedDepth images are depth maps, not board "
                         "photos (expected jpeg or png)", field="image_topic")
    return decode_image(bytes(np.asarray(msg.data, np.uint8)), topic)


def image_array(msg, msgtype: str, topic: str):
    """(array, None) or (None, Reason) for one image message; InputError for a topic whose
    encoding handeye does not read."""
    if msgtype == IMAGE:
        return _raw(msg, topic)
    if msgtype == COMPRESSED:
        return _compressed(msg, topic)
    raise InputError(f"topic '{topic}' holds {msgtype}, not an image", field="image_topic")


_MODELS = {"plumb_bob": "radtan5", "": "radtan5", "rational_polynomial": "rational",
           "equidistant": "fisheye", "fisheye": "fisheye"}


def camera_model(msg, topic: str):
    """CameraInfo (ROS 1 `K`/`D` or ROS 2 `k`/`d`) -> CameraModel, or InputError naming the topic
    (an uncalibrated camera publishes K = 0)."""

    K = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), float).reshape(-1)
    D = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), float).reshape(-1)
    model = _MODELS.get(str(msg.distortion_model).lower())
    if model is None:
        raise InputError(f"topic '{topic}': distortion model '{msg.distortion_model}' is not one "
                         "handeye reads (expected plumb_bob, rational_polynomial or equidistant)",
                         field="camera_info")
    if K.size != 9 or K[0] <= 0 or K[4] <= 0:
        raise InputError(f"topic '{topic}': the camera_info holds no calibration (K = "
                         f"{K.tolist()}); give --camera CAMERA.yaml or let handeye estimate the "
                         "intrinsics (--no-camera-info, use_camera_info: false)", field="camera_info")
    if model == "rational" and D.size < 8:
        D = np.r_[D, np.zeros(8 - D.size)]
    try:
        return CameraModel(K.reshape(3, 3), D, int(msg.width) or None, int(msg.height) or None,
                           model)
    except ValueError as exc:
        raise InputError(f"topic '{topic}': {exc}", field="camera_info") from None
