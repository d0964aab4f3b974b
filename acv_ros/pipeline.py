"""The stereo pipeline shared by the live node and offline bag processing.

``(left image, right image, left CameraInfo, right CameraInfo) -> PipelineResult``: the
messages are duck-typed (rclpy messages and rosbags dataclasses both work), each image an
``Image`` or a JPEG / PNG ``CompressedImage`` (decoded by
:func:`~acv_ros.conversions.image_to_array`; one side may be raw and the other compressed).
With ``rectify`` the decoded images are raw camera images, remapped into the rectified frame
of their camera_info (:class:`~acv_ros.camera.Rectifier`) before matching; everything after
that is as if rectified images had come in. The result is NumPy arrays plus every
``stereo_msgs/DisparityImage`` field, computed as the ROS conventions say:

- ``f = fx`` and ``t = -Tx / fx`` from the *right* projection matrix; ``Z = f t / d``.
- ``d = d_net - (cx_L - cx_R)``: the network's pixel disparity moved into the rectified
  frame when the principal points differ.
- Invalid pixels (beyond the requested max disparity, non-finite, below
  ``confidence_threshold``, or ``d < min_disparity``) hold ``min_disparity - 1``, strictly
  below ``min_disparity``; depth is NaN there (and everywhere if the calibration has no
  positive baseline and focal length).
- ``max_disparity = max_disparity_px - (cx_L - cx_R)`` at output scale, ``delta_d`` the
  sub-pixel step (> 0), ``valid_window`` the whole image once its size is known (the network
  computes every pixel).
- The point cloud (:func:`point_cloud`, :func:`points_message`) back-projects every pixel with
  the left ``P``: ``Z`` is the depth, ``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``, NaN
  where the depth is (and beyond ``points_max_depth_m``), coloured from the left image.

The rclpy message builders at the bottom import the message packages lazily, so the bag tools
can use the pipeline where rclpy is not installed.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from acv_core.errors import InputError
from acv_ros.camera import CameraWarning, Rectifier, StereoCamera
from acv_ros.conversions import FrameError, float_image_fields, image_to_array, to_uint8_buffer
from acv_ros.diagnostics import KeyedThrottle

__all__ = [
    'DELTA_D_NET_PX',
    'POINT_FIELDS',
    'PipelineConfig',
    'PipelineResult',
    'StereoPipeline',
    'build_matcher',
    'build_pipeline',
    'confidence_message',
    'config_from_parameters',
    'depth_message',
    'disparity_message',
    'float_image_message',
    'point_cloud',
    'points_message',
]

# The network regresses a continuous disparity (soft-argmin over the cost volume); this is
# the step reported as ``delta_d`` at network scale, the same sub-pixel resolution as
# OpenCV's block matchers (4 fractional bits).
DELTA_D_NET_PX = 1.0 / 16.0
#: The float32 fields of each ``points2`` point, in order (``rgb`` holds 0x00RRGGBB's bits),
#: at byte offsets 0, 4, 8, 12: stereo_image_proc's layout without padding.
POINT_FIELDS = ('x', 'y', 'z', 'rgb')

_LOG = logging.getLogger('acv_ros.pipeline')


class Matcher(Protocol):
    """What the pipeline needs from :class:`acv_core.inference.session.StereoMatcher`."""

    def match(
        self,
        left: np.ndarray,
        right: np.ndarray,
        *,
        color_order: str = ...,
        max_disparity_px: int | None = ...,
        input_scale: float | None = ...,
    ) -> Any: ...


@dataclass(frozen=True)
class PipelineConfig:
    """The values that may change between two frames (the node's runtime parameters)."""

    max_disparity_px: int = 192
    min_disparity: int = 0
    input_scale: float = 1.0
    confidence_threshold: float = 0.0
    #: Points farther than this are NaN in the point cloud; 0: no limit.
    points_max_depth_m: float = 0.0

    def __post_init__(self) -> None:
        if self.max_disparity_px <= 0:
            raise ValueError(f'max_disparity_px must be positive, got {self.max_disparity_px}')
        if not self.input_scale > 0.0:
            raise ValueError(f'input_scale must be positive, got {self.input_scale}')
        if not 0.0 <= self.confidence_threshold <= 1.0:
            raise ValueError(
                f'confidence_threshold must be in [0, 1], got {self.confidence_threshold}'
            )
        if not (math.isfinite(self.points_max_depth_m) and self.points_max_depth_m >= 0.0):
            raise ValueError(
                f'points_max_depth_m must be >= 0, got {self.points_max_depth_m}'
            )


@dataclass(frozen=True)
class PipelineResult:
    """One processed stereo frame: arrays ``(H, W)`` at input resolution, and message fields.

    ``disparity`` (float32, rectified-frame pixels) holds ``invalid_value`` (``min_disparity
    - 1``) where ``valid`` is False; ``depth`` (float32 metres) is NaN there;
    ``confidence`` (float32, 0..1) is the network's own, unmasked.
    ``valid_window`` is ``(x_offset, y_offset, width, height)``. ``network_max_disparity``
    is the range the network ran over, in input pixels (the request, or the wider range its
    weights were trained over). ``left_pixels`` is the left image as matched (decoded and,
    with ``rectify``, rectified), in ``color_order``.
    """

    header: Any
    stamp_ns: int
    disparity: np.ndarray
    valid: np.ndarray
    confidence: np.ndarray
    depth: np.ndarray
    f: float
    t: float
    min_disparity: float
    max_disparity: float
    delta_d: float
    valid_window: tuple[int, int, int, int]
    camera: StereoCamera
    config: PipelineConfig
    inference_ms: float
    processing_ms: float
    network_max_disparity: float
    left_pixels: np.ndarray
    color_order: str
    warnings: tuple[CameraWarning, ...] = field(default=())

    @property
    def width(self) -> int:
        return int(self.disparity.shape[1])

    @property
    def height(self) -> int:
        return int(self.disparity.shape[0])

    @property
    def invalid_value(self) -> float:
        return self.min_disparity - 1.0


class StereoPipeline:
    """Converts, matches and post-processes stereo frames; one call per frame, one thread.

    ``on_warning(key, message)`` receives camera_info warnings; by default they are logged
    through :mod:`logging`, throttled per key. ``rectify`` (fixed for the pipeline's life)
    takes raw camera images and rectifies them from their camera_info first.
    """

    def __init__(
        self,
        matcher: Matcher,
        *,
        config: PipelineConfig | None = None,
        on_warning: Callable[[str, str], None] | None = None,
        rectify: bool = False,
    ) -> None:
        self.matcher = matcher
        self._config = config if config is not None else PipelineConfig()
        self._on_warning = on_warning if on_warning is not None else _ThrottledLog().warn
        self.rectifier = Rectifier() if rectify else None

    @property
    def config(self) -> PipelineConfig:
        return self._config

    @config.setter
    def config(self, value: PipelineConfig) -> None:
        # One reference assignment: a frame in progress keeps the config it started with.
        self._config = value

    def update(self, **changes: Any) -> PipelineConfig:
        """Replace some config fields (validated) and return the new config."""
        self._config = replace(self._config, **changes)
        return self._config

    def beyond_trained_range(self) -> str | None:
        """Why the config's max disparity at its input scale runs the network beyond the
        range its weights were trained at (the matcher's ``beyond_trained_range``), or None:
        where it does not, or for a matcher that cannot say."""
        check = getattr(self.matcher, 'beyond_trained_range', None)
        config = self._config
        return None if check is None else check(config.max_disparity_px, config.input_scale)

    def process(
        self,
        left: Any,
        right: Any,
        left_info: Any,
        right_info: Any,
        *,
        config: PipelineConfig | None = None,
    ) -> PipelineResult:
        """Process one frame; raises :class:`~acv_ros.conversions.FrameError` with a reason.

        Images the matcher refuses (e.g. below its minimum size) raise ``'bad_input'``, a
        calibration that cannot rectify ``'bad_calibration'``; other errors from the matcher
        (device failures) propagate as they are, and the node counts them as
        ``'inference_error'``.
        """
        started = time.perf_counter()
        cfg = config if config is not None else self._config
        left_image = image_to_array(left)
        right_image = image_to_array(right)
        if left_image.pixels.shape[:2] != right_image.pixels.shape[:2]:
            raise FrameError(
                'size_mismatch',
                f'left image is {left_image.pixels.shape[1]}x{left_image.pixels.shape[0]}, '
                f'right is {right_image.pixels.shape[1]}x{right_image.pixels.shape[0]}',
            )
        if left_image.encoding != right_image.encoding:
            raise FrameError(
                'encoding_mismatch',
                f'left image is {left_image.encoding}, right is {right_image.encoding}',
            )
        height, width = left_image.pixels.shape[:2]
        left_pixels, right_pixels = left_image.pixels, right_image.pixels
        if self.rectifier is not None:
            left_pixels, right_pixels = self.rectifier.rectify(
                left_pixels, right_pixels, left_info, right_info
            )
        camera = StereoCamera.from_camera_info(left_info, right_info, image_size=(width, height))
        for warning in camera.warnings:
            self._on_warning(warning.key, warning.message)

        color_order = 'bgr' if left_image.color_order == 'bgr' else 'rgb'
        try:
            matched = self.matcher.match(
                left_pixels,
                right_pixels,
                color_order=color_order,
                max_disparity_px=cfg.max_disparity_px,
                input_scale=cfg.input_scale,
            )
        except InputError as exc:  # e.g. smaller than the network's minimum size
            raise FrameError('bad_input', str(exc)) from exc
        return self._finish(left, camera, cfg, matched, started, left_pixels=left_pixels,
                            color_order=left_image.color_order)

    def _finish(
        self, left: Any, camera: StereoCamera, cfg: PipelineConfig, matched: Any, started: float,
        *, left_pixels: np.ndarray, color_order: str,
    ) -> PipelineResult:
        d_net = np.asarray(matched.disparity, dtype=np.float32)
        confidence = np.asarray(matched.confidence, dtype=np.float32)
        height, width = camera.height, camera.width
        if d_net.shape != (height, width) or confidence.shape != (height, width):
            raise RuntimeError(
                f'matcher returned {d_net.shape} for a {width}x{height} image'
            )
        offset = np.float32(camera.cx_offset_px)
        disparity = d_net - offset
        valid = np.asarray(matched.valid, dtype=bool) & np.isfinite(disparity)
        valid &= disparity >= np.float32(cfg.min_disparity)
        if cfg.confidence_threshold > 0.0:
            valid &= confidence >= np.float32(cfg.confidence_threshold)
        invalid_value = np.float32(cfg.min_disparity - 1.0)
        disparity = np.where(valid, disparity, invalid_value).astype(np.float32, copy=False)

        depth = np.full((height, width), np.nan, dtype=np.float32)
        if camera.usable_for_depth:
            positive = valid & (disparity > 0.0)
            focal_baseline = np.float32(camera.focal_px * camera.baseline_m)
            np.divide(focal_baseline, disparity, out=depth, where=positive)

        scale = cfg.input_scale if math.isfinite(cfg.input_scale) else 1.0
        max_disparity_px = float(getattr(matched, 'max_disparity_px', cfg.max_disparity_px))
        return PipelineResult(
            header=getattr(left, 'header', None),
            stamp_ns=_stamp_ns(left),
            disparity=disparity,
            valid=valid,
            confidence=confidence,
            depth=depth,
            f=camera.focal_px if math.isfinite(camera.focal_px) else 0.0,
            t=camera.baseline_m if math.isfinite(camera.baseline_m) else 0.0,
            min_disparity=float(cfg.min_disparity),
            max_disparity=max_disparity_px - camera.cx_offset_px,
            delta_d=DELTA_D_NET_PX / scale,
            valid_window=(0, 0, width, height),
            camera=camera,
            config=cfg,
            inference_ms=float(getattr(matched, 'inference_ms', math.nan)),
            processing_ms=(time.perf_counter() - started) * 1e3,
            network_max_disparity=float(
                getattr(matched, 'network_max_disparity_px', max_disparity_px)
            ),
            left_pixels=left_pixels,
            color_order=color_order,
            warnings=camera.warnings,
        )


def config_from_parameters(values: Mapping[str, Any]) -> PipelineConfig:
    """The pipeline config for ``stereo_node`` parameter values (missing ones: defaults)."""
    from acv_ros.params import defaults

    merged = {**defaults(), **values}
    return PipelineConfig(
        max_disparity_px=int(merged['max_disparity']),
        min_disparity=int(merged['min_disparity']),
        input_scale=float(merged['input_scale']),
        confidence_threshold=float(merged['confidence_threshold']),
        points_max_depth_m=float(merged['points_max_depth']),
    )


def build_matcher(values: Mapping[str, Any]) -> Any:
    """The :class:`~acv_core.inference.session.StereoMatcher` that ``stereo_node`` parameters
    describe.

    Raises :class:`~acv_core.errors.AcvError` subclasses for missing, corrupt or mismatched
    weights and unavailable devices.
    """
    from acv_core.inference.session import StereoMatcher
    from acv_ros.params import defaults

    merged = {**defaults(), **values}
    return StereoMatcher(
        str(merged['model']),
        weights=str(merged['weights']) or None,
        device=str(merged['device']),
        precision=str(merged['precision']),
        max_disparity_px=int(merged['max_disparity']),
        input_scale=float(merged['input_scale']),
        threads=int(merged['threads']) or None,
        sgbm_fusion=bool(merged['sgbm_fusion']),
        backend=str(merged['backend']),
    )


def build_pipeline(
    values: Mapping[str, Any],
    *,
    matcher: Matcher | None = None,
    on_warning: Callable[[str, str], None] | None = None,
) -> StereoPipeline:
    """The pipeline ``stereo_node`` runs for these parameter values (same names and defaults).

    ``matcher`` replaces the one :func:`build_matcher` would build.
    """
    from acv_ros.params import defaults

    return StereoPipeline(
        build_matcher(values) if matcher is None else matcher,
        config=config_from_parameters(values),
        on_warning=on_warning,
        rectify=bool({**defaults(), **values}['rectify']),
    )


class _ThrottledLog:
    def __init__(self) -> None:
        self._throttle = KeyedThrottle()

    def warn(self, key: str, message: str) -> None:
        allowed, suppressed = self._throttle.allow(key)
        if allowed:
            more = f' ({suppressed} more since last report)' if suppressed else ''
            _LOG.warning('%s%s', message, more)


def point_cloud(result: PipelineResult) -> np.ndarray:
    """``(H, W, 4)`` little-endian float32 ``x, y, z, rgb`` (:data:`POINT_FIELDS`) of a result.

    Metres in the left optical frame: ``Z`` is the depth (``f t / d``), ``X = (u - cx) Z / fx``
    and ``Y = (v - cy) Z / fy`` with the left ``P``'s intrinsics; all three NaN where the depth
    is NaN, beyond ``points_max_depth_m`` (when > 0) or without usable intrinsics. ``rgb``
    holds the bits of ``0x00RRGGBB`` from the left image (grey for mono, the high byte of
    16-bit), at every pixel, as stereo_image_proc's point cloud does.
    """
    camera, cfg = result.camera, result.config
    height, width = result.height, result.width
    cloud = np.empty((height, width, 4), dtype='<f4')
    depth = cloud[:, :, 2]
    depth[...] = result.depth
    fx, fy, cx, cy = (camera.left_fx_px, camera.left_fy_px, camera.left_cx_px,
                      camera.left_cy_px)
    if not (all(math.isfinite(v) for v in (fx, fy, cx, cy)) and fx > 0.0 and fy > 0.0):
        depth[...] = np.nan
    if cfg.points_max_depth_m > 0.0:
        depth[depth > np.float32(cfg.points_max_depth_m)] = np.nan
    columns = np.arange(width, dtype=np.float32) - np.float32(cx)
    rows = np.arange(height, dtype=np.float32) - np.float32(cy)
    np.multiply(columns[np.newaxis, :], depth / np.float32(fx), out=cloud[:, :, 0])
    np.multiply(rows[:, np.newaxis], depth / np.float32(fy), out=cloud[:, :, 1])
    cloud.view('<u4')[:, :, 3] = _packed_rgb(result.left_pixels, result.color_order)
    return cloud


def _packed_rgb(pixels: np.ndarray, color_order: str) -> np.ndarray:
    """``(H, W)`` uint32 ``0x00RRGGBB`` of an ``(H, W)`` or ``(H, W, 3)`` image."""
    if pixels.dtype == np.uint16:
        pixels = pixels >> 8
    if pixels.ndim == 2:
        red = green = blue = pixels
    else:
        red, green, blue = (pixels[:, :, i] for i in ((2, 1, 0) if color_order == 'bgr'
                                                       else (0, 1, 2)))
    return ((red.astype(np.uint32) << 16) | (green.astype(np.uint32) << 8)
            | blue.astype(np.uint32))


def _stamp_ns(msg: Any) -> int:
    try:
        stamp = msg.header.stamp
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    except (AttributeError, TypeError, ValueError):
        return 0


# --- rclpy message builders ---------------------------------------------------------------


def float_image_message(values: np.ndarray, header: Any) -> Any:
    """A ``sensor_msgs/msg/Image`` (32FC1) holding ``values``, with ``header`` copied in."""
    from sensor_msgs.msg import Image

    fields = float_image_fields(values)
    msg = Image()
    msg.header = header
    msg.height = fields['height']
    msg.width = fields['width']
    msg.encoding = fields['encoding']
    msg.is_bigendian = fields['is_bigendian']
    msg.step = fields['step']
    msg.data = to_uint8_buffer(fields['data'])
    return msg


def disparity_message(result: PipelineResult, header: Any | None = None) -> Any:
    """The ``stereo_msgs/msg/DisparityImage`` of ``result`` (left header unless given)."""
    from sensor_msgs.msg import RegionOfInterest
    from stereo_msgs.msg import DisparityImage

    header = result.header if header is None else header
    msg = DisparityImage()
    msg.header = header
    msg.image = float_image_message(result.disparity, header)
    msg.f = float(result.f)
    msg.t = float(result.t)
    x, y, width, height = result.valid_window
    msg.valid_window = RegionOfInterest(
        x_offset=x, y_offset=y, width=width, height=height, do_rectify=False
    )
    msg.min_disparity = float(result.min_disparity)
    msg.max_disparity = float(result.max_disparity)
    msg.delta_d = float(result.delta_d)
    return msg


def depth_message(result: PipelineResult, header: Any | None = None) -> Any:
    """Depth in metres as ``32FC1`` (NaN where invalid), left header unless given."""
    return float_image_message(result.depth, result.header if header is None else header)


def confidence_message(result: PipelineResult, header: Any | None = None) -> Any:
    """The network's confidence (0..1) as ``32FC1``, left header unless given."""
    return float_image_message(result.confidence, result.header if header is None else header)


def points_message(result: PipelineResult, header: Any | None = None) -> Any:
    """The organised ``sensor_msgs/msg/PointCloud2`` (H x W, :func:`point_cloud`) of a result.

    Fields ``x``, ``y``, ``z``, ``rgb`` (FLOAT32, offsets 0, 4, 8, 12), ``point_step`` 16,
    ``row_step`` 16 W, little-endian, ``is_dense`` False; left header unless given.
    """
    from sensor_msgs.msg import PointCloud2, PointField

    cloud = point_cloud(result)
    msg = PointCloud2()
    msg.header = result.header if header is None else header
    msg.height, msg.width = result.height, result.width
    msg.fields = [
        PointField(name=name, offset=4 * index, datatype=PointField.FLOAT32, count=1)
        for index, name in enumerate(POINT_FIELDS)
    ]
    msg.is_bigendian = False
    msg.point_step = 4 * len(POINT_FIELDS)
    msg.row_step = msg.point_step * result.width
    msg.data = to_uint8_buffer(cloud)
    msg.is_dense = False
    return msg
