"""``acv-bag sample``: a synthetic rectified stereo recording with ground-truth disparity.

Each frame is one scene of :func:`acv_core.datasets.synthetic.generate_pair` (the held-out
validation distribution, seeds apart from training and from the validation set), written as
``/left/image_rect``, ``/right/image_rect``, ``/left/camera_info``, ``/right/camera_info``
and the ground truth ``/gt/disparity`` (``stereo_msgs/DisparityImage``) plus
``/gt/non_occluded`` (``mono8``, 255 where the left pixel is visible in the right view).

The calibration is that of a real rectified pair: the right ``P`` carries
``Tx = -fx * baseline``, and the principal points differ (``cx_R = cx_L + CX_SHIFT_PX``).
The images are rendered with pixel disparity ``d_img = x_L - x_R``; in the rectified frame
the disparity is ``d = d_img - (cx_L - cx_R) = d_img + CX_SHIFT_PX``, and that is what
``/gt/disparity`` holds, so that ``Z = f t / d`` is the true depth. Everything is fixed by
``--seed``.

``--compressed jpeg|png`` writes the images as ``sensor_msgs/CompressedImage`` on
``/left/image_rect/compressed`` and ``/right/image_rect/compressed``, encoded as
image_transport's compressed publisher does (:func:`acv_ros.conversions.compress_image`); the
ground truth stays lossless.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from acv_core.datasets.synthetic import VALIDATION_SEED_BASE, SceneConfig, generate_pair
from acv_core.errors import InputError
from acv_ros.bag.io import STORAGES, BagError, BagWriter, TopicNames, add_topic_arguments
from acv_ros.conversions import COMPRESSIONS, compress_image, float_image_fields

__all__ = [
    'CX_SHIFT_PX',
    'SAMPLE_ENCODINGS',
    'SampleCamera',
    'camera_info_message',
    'compressed_image_message',
    'configure_parser',
    'disparity_image_message',
    'image_message',
    'run',
    'write_sample',
]

#: Encodings ``--encoding`` accepts.
SAMPLE_ENCODINGS = ('rgb8', 'bgr8', 'mono8', 'mono16', 'rgba8', 'bgra8')
#: Principal-point difference of the sample calibration: ``cx_R - cx_L`` in pixels.
CX_SHIFT_PX = 2.0
#: Focal length as a fraction of the image width (a ~70 degree horizontal field of view).
FOCAL_PER_WIDTH = 0.7
#: Stereo baseline of the sample camera in metres.
BASELINE_M = 0.12
#: First header stamp (seconds since the epoch): a fixed date, so bags are reproducible.
START_STAMP_S = 1_700_000_000
#: The sub-pixel step reported in the ground-truth DisparityImage.
GT_DELTA_D_PX = 1.0 / 256.0
#: Seeds of sample scenes start here (above the fixed validation set's seeds).
SAMPLE_SEED_BASE = VALIDATION_SEED_BASE + 1_000_000
#: Seeds per --seed value (the most pairs one sample bag can hold).
SEEDS_PER_SAMPLE = 100_000
#: Delay (ns) between a frame's stamp and the log time of each message, in writing order.
_LOG_DELAYS_NS = {
    'left_info': 1_000_000,
    'right_info': 1_100_000,
    'left': 2_000_000,
    'right': 2_300_000,
    'gt': 3_000_000,
    'noc': 3_100_000,
}
LEFT_FRAME = 'left_camera_optical_frame'
RIGHT_FRAME = 'right_camera_optical_frame'
GT_TOPIC = '/gt/disparity'
NOC_TOPIC = '/gt/non_occluded'


@dataclass(frozen=True)
class SampleCamera:
    """The rectified calibration of a sample bag."""

    width: int
    height: int
    focal_px: float
    baseline_m: float
    cx_left_px: float
    cx_right_px: float
    cy_px: float

    @classmethod
    def for_size(cls, width: int, height: int) -> SampleCamera:
        cx_left = (width - 1) / 2.0 - CX_SHIFT_PX / 2.0
        return cls(
            width=width,
            height=height,
            focal_px=round(FOCAL_PER_WIDTH * width, 3),
            baseline_m=BASELINE_M,
            cx_left_px=cx_left,
            cx_right_px=cx_left + CX_SHIFT_PX,
            cy_px=(height - 1) / 2.0,
        )

    @property
    def cx_offset_px(self) -> float:
        """``cx_L - cx_R``, subtracted from image disparities to get rectified ones."""
        return self.cx_left_px - self.cx_right_px

    def projection(self, side: str) -> np.ndarray:
        f = self.focal_px
        cx = self.cx_left_px if side == 'left' else self.cx_right_px
        tx = 0.0 if side == 'left' else -f * self.baseline_m
        return np.array([f, 0.0, cx, tx, 0.0, f, self.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0])


def _header(ts: Any, stamp_ns: int, frame_id: str) -> Any:
    time_cls = ts.types['builtin_interfaces/msg/Time']
    header_cls = ts.types['std_msgs/msg/Header']
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return header_cls(stamp=time_cls(sec=sec, nanosec=nanosec), frame_id=frame_id)


def image_message(ts: Any, pixels: np.ndarray, encoding: str, stamp_ns: int,
                  frame_id: str) -> Any:
    """A rosbags ``sensor_msgs/msg/Image`` of ``pixels`` (rows packed, little-endian)."""
    height, width = pixels.shape[:2]
    row = pixels.reshape(height, -1)
    data = np.ascontiguousarray(row.astype(row.dtype.newbyteorder('<'), copy=False))
    return ts.types['sensor_msgs/msg/Image'](
        header=_header(ts, stamp_ns, frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=data.shape[1] * data.dtype.itemsize,
        data=data.reshape(-1).view(np.uint8),
    )


def compressed_image_message(ts: Any, pixels: np.ndarray, encoding: str, stamp_ns: int,
                             frame_id: str, *, compression: str) -> Any:
    """A rosbags ``sensor_msgs/msg/CompressedImage`` of ``pixels``, as image_transport writes."""
    fmt, data = compress_image(pixels, encoding, compression)
    return ts.types['sensor_msgs/msg/CompressedImage'](
        header=_header(ts, stamp_ns, frame_id), format=fmt, data=data)


def camera_info_message(ts: Any, camera: SampleCamera, side: str, stamp_ns: int) -> Any:
    """A rosbags ``sensor_msgs/msg/CameraInfo`` of one view of a rectified pair."""
    p = camera.projection(side)
    k = np.array([p[0], 0.0, p[2], 0.0, p[5], p[6], 0.0, 0.0, 1.0])
    roi_cls = ts.types['sensor_msgs/msg/RegionOfInterest']
    return ts.types['sensor_msgs/msg/CameraInfo'](
        header=_header(ts, stamp_ns, LEFT_FRAME if side == 'left' else RIGHT_FRAME),
        height=camera.height,
        width=camera.width,
        distortion_model='plumb_bob',
        d=np.zeros(5),
        k=k,
        r=np.eye(3).reshape(-1),
        p=p,
        binning_x=0,
        binning_y=0,
        roi=roi_cls(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def disparity_image_message(ts: Any, disparity: np.ndarray, camera: SampleCamera,
                            stamp_ns: int, *, max_disparity: float) -> Any:
    """A rosbags ``stereo_msgs/msg/DisparityImage`` holding a (ground-truth) disparity."""
    header = _header(ts, stamp_ns, LEFT_FRAME)
    fields = float_image_fields(disparity.astype(np.float32))
    image = ts.types['sensor_msgs/msg/Image'](header=header, **fields)
    height, width = disparity.shape
    roi_cls = ts.types['sensor_msgs/msg/RegionOfInterest']
    return ts.types['stereo_msgs/msg/DisparityImage'](
        header=header,
        image=image,
        f=float(camera.focal_px),
        t=float(camera.baseline_m),
        valid_window=roi_cls(x_offset=0, y_offset=0, height=height, width=width,
                             do_rectify=False),
        min_disparity=0.0,
        max_disparity=float(max_disparity),
        delta_d=GT_DELTA_D_PX,
    )


def _encode(rgb: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == 'rgb8':
        return rgb
    if encoding == 'bgr8':
        return np.ascontiguousarray(rgb[:, :, ::-1])
    if encoding == 'rgba8':
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2RGBA)
    if encoding == 'bgra8':
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGRA)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    if encoding == 'mono8':
        return grey
    if encoding == 'mono16':
        return grey.astype(np.uint16) * 257
    raise BagError(f'unsupported sample encoding {encoding!r}; expected one of '
                   f'{", ".join(SAMPLE_ENCODINGS)}')


def parse_size(text: str) -> tuple[int, int]:
    """``'320x192'`` -> ``(320, 192)``."""
    width, sep, height = text.lower().partition('x')
    try:
        size = (int(width), int(height))
    except ValueError:
        size = (0, 0)
    if not sep or min(size) < 32:
        raise BagError(f'--size {text!r}: expected WIDTHxHEIGHT, both at least 32')
    return size


def scene_seed(seed: int, index: int) -> int:
    """The :func:`generate_pair` seed of frame ``index`` of the sample with ``--seed seed``."""
    return SAMPLE_SEED_BASE + seed * SEEDS_PER_SAMPLE + index


def write_sample(
    out: str | Path,
    *,
    pairs: int = 8,
    size: tuple[int, int] = (320, 192),
    encoding: str = 'rgb8',
    storage: str = 'mcap',
    seed: int = 0,
    max_disparity_px: float | None = None,
    rate_hz: float = 10.0,
    topics: TopicNames | None = None,
    overwrite: bool = False,
    progress: bool = False,
    compression: str | None = None,
) -> SampleCamera:
    """Write a sample bag; returns its calibration. ``max_disparity_px`` defaults to width/5.

    ``compression`` (``'jpeg'`` or ``'png'``) stores the images as CompressedImage, by default
    on ``/left/image_rect/compressed`` and ``/right/image_rect/compressed``.
    """
    if not 1 <= pairs <= SEEDS_PER_SAMPLE:
        raise BagError(f'--pairs must be between 1 and {SEEDS_PER_SAMPLE}, got {pairs}')
    if seed < 0:
        raise BagError(f'--seed must be >= 0, got {seed}')
    if rate_hz <= 0:
        raise BagError(f'--rate must be > 0, got {rate_hz}')
    if encoding not in SAMPLE_ENCODINGS:
        _encode(np.zeros((1, 1, 3), np.uint8), encoding)
    if compression is not None and compression not in COMPRESSIONS:
        raise BagError(f'--compressed must be one of {", ".join(COMPRESSIONS)}, got '
                       f'{compression!r}')
    width, height = size
    max_disp = float(max_disparity_px) if max_disparity_px is not None else round(width / 5.0)
    if not 1.0 <= max_disp < width:
        raise BagError(f'--max-disparity must be in [1, width), got {max_disp:g}')
    names = topics or TopicNames.for_inputs(compressed=compression is not None)
    image_type = 'sensor_msgs/msg/Image' if compression is None else (
        'sensor_msgs/msg/CompressedImage')

    def image(pixels: np.ndarray, stamp: int, frame_id: str) -> Any:
        if compression is None:
            return image_message(ts, pixels, encoding, stamp, frame_id)
        return compressed_image_message(ts, pixels, encoding, stamp, frame_id,
                                        compression=compression)
    camera = SampleCamera.for_size(width, height)
    config = SceneConfig.validation()
    period_ns = round(1e9 / rate_hz)
    with BagWriter(out, storage=storage, overwrite=overwrite) as writer:
        ts = writer.typestore
        writer.add_topic(names.left_info, 'sensor_msgs/msg/CameraInfo')
        writer.add_topic(names.right_info, 'sensor_msgs/msg/CameraInfo')
        writer.add_topic(names.left, image_type)
        writer.add_topic(names.right, image_type)
        writer.add_topic(GT_TOPIC, 'stereo_msgs/msg/DisparityImage')
        writer.add_topic(NOC_TOPIC, 'sensor_msgs/msg/Image')
        frames = range(pairs)
        if progress:
            from tqdm import tqdm

            frames = tqdm(frames, desc='sample', unit='pair', file=sys.stderr)
        for index in frames:
            try:
                scene = generate_pair(scene_seed(seed, index), height=height, width=width,
                                      max_disparity_px=max_disp, config=config)
            except InputError as exc:
                raise BagError(f'cannot render scene {index}: {exc}') from None
            stamp = START_STAMP_S * 1_000_000_000 + index * period_ns
            gt = scene.disparity - np.float32(camera.cx_offset_px)
            noc = np.where(scene.non_occluded, 255, 0).astype(np.uint8)
            messages = {
                'left_info': (names.left_info, camera_info_message(ts, camera, 'left', stamp)),
                'right_info': (names.right_info,
                               camera_info_message(ts, camera, 'right', stamp)),
                'left': (names.left, image(_encode(scene.left, encoding), stamp, LEFT_FRAME)),
                'right': (names.right, image(_encode(scene.right, encoding), stamp,
                                             RIGHT_FRAME)),
                'gt': (GT_TOPIC, disparity_image_message(
                    ts, gt, camera, stamp, max_disparity=max_disp - camera.cx_offset_px)),
                'noc': (NOC_TOPIC, image_message(ts, noc, 'mono8', stamp, LEFT_FRAME)),
            }
            for key, (topic, message) in messages.items():
                writer.write(topic, stamp + _LOG_DELAYS_NS[key], message)
    return camera


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('out', type=Path, help='rosbag2 directory to create')
    parser.add_argument('--pairs', type=int, default=8, help='number of stereo frames (8)')
    parser.add_argument('--size', default='320x192', metavar='WxH',
                        help='image size (320x192)')
    parser.add_argument('--encoding', choices=SAMPLE_ENCODINGS, default='rgb8')
    parser.add_argument('--compressed', choices=COMPRESSIONS, metavar='jpeg|png',
                        help='write the images as sensor_msgs/CompressedImage (on '
                             '.../image_rect/compressed by default), as image_transport does')
    parser.add_argument('--storage', choices=tuple(STORAGES), default='mcap')
    parser.add_argument('--seed', type=int, default=0, help='fixes every scene (0)')
    parser.add_argument('--max-disparity', type=float, metavar='PX',
                        help='largest image disparity of the scenes (default width/5)')
    parser.add_argument('--rate', type=float, default=10.0, metavar='HZ',
                        help='frame rate of the stamps (10)')
    add_topic_arguments(parser, image_default=', or .../compressed with --compressed')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag')


def run(args: argparse.Namespace) -> int:
    defaults = TopicNames.for_inputs(compressed=args.compressed is not None)
    camera = write_sample(
        args.out,
        pairs=args.pairs,
        size=parse_size(args.size),
        encoding=args.encoding,
        storage=args.storage,
        seed=args.seed,
        max_disparity_px=args.max_disparity,
        rate_hz=args.rate,
        topics=TopicNames.from_args(args, images=(defaults.left, defaults.right)),
        overwrite=args.overwrite,
        progress=True,
        compression=args.compressed,
    )
    print(
        f'acv-bag sample: wrote {args.pairs} {camera.width}x{camera.height} {args.encoding} '
        f'{args.compressed.upper() + " " if args.compressed else ""}pairs to {args.out} '
        f'(f = {camera.focal_px:g} px, baseline = {camera.baseline_m:g} m, '
        f'cx_L - cx_R = {camera.cx_offset_px:g} px)',
        file=sys.stderr,
    )
    return 0
