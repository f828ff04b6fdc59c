"""Image messages → RGB frames. Decoders are looked up, not branched.

Two tables: message types (schema name → an adapter that reads the fields of that message, whatever
the container's decoder produced) and pixel encodings (encoding → channels, dtype and a conversion to
RGB). Row padding (``step``) and endianness are honoured; dimensions are checked against the data
before anything is allocated. Compressed images trust their magic bytes over the ``format`` string
(image_transport writes things like ``bgr8; jpeg compressed bgr8``).

Timestamps: the header stamp (normalised: ``nanosec >= 1e9`` is carried into the seconds), falling
back to the log time when the stamp is zero.

A JPEG whose network crop needs fewer pixels than it has is decoded at 1/2, 1/4 or 1/8 of its size
(libjpeg-turbo's DCT scaling: the smaller inverse transform, not a resize afterwards), when the caller
says how far it may be reduced (:func:`to_frame`'s ``scale_for``); the frame then knows the image's
own size and how its pixels map onto it (:attr:`Frame.to_image`).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.core.transforms import Affine
from graspbag.errors import GraspbagError
from graspbag.io.recordings import RawMessage, b64_or_bytes, short

MAX_PIXELS = 64_000_000  #: larger images are refused before any allocation (or decoding)
MAX_SIDE_PX = 65_500  #: longer sides are refused: the heatmap is a JPEG, whose sides end at 65535
MAX_STAMP_NS = 2**63 - 1  #: MCAP log times and protobuf timestamps end here (year 2262)


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class FrameError(GraspbagError):
    """One image message cannot be decoded; the run records it and goes on."""


@dataclass(frozen=True, slots=True)
class Frame:
    rgb: NDArray[np.uint8]  #: (H, W, 3)
    stamp_ns: int
    frame_id: str
    topic: str
    log_time_ns: int
    encoding: str
    #: what the JPEG decoder recovered from (data damaged but decodable: the frame is processed anyway)
    warning: str | None = None
    scale: int = 1  #: ``rgb`` is the image at 1/scale of its size in each direction (a scaled JPEG decode)

    @property
    def width_px(self) -> int:
        """The image's own width (``rgb``'s times :attr:`scale`)."""
        return int(self.rgb.shape[1]) * self.scale

    @property
    def height_px(self) -> int:
        return int(self.rgb.shape[0]) * self.scale

    @property
    def to_image(self) -> Affine:
        """``rgb``'s pixels → the image's (:meth:`Affine.reduced`)."""
        return Affine.reduced(self.scale)


@dataclass(frozen=True, slots=True)
class ImageFields:
    """What an image message says, in one shape for every message type."""

    stamp_ns: int
    frame_id: str
    compressed: bool
    data: bytes
    width: int = 0
    height: int = 0
    encoding: str = ""  #: pixel encoding, or the compressed ``format`` string
    step: int = 0
    big_endian: bool = False


def _stamp(sec: Any, nsec: Any) -> int:
    s, n = int(sec or 0), int(nsec or 0)
    stamp = s * 1_000_000_000 + n  # also normalises nanosec >= 1e9
    if not 0 <= stamp <= MAX_STAMP_NS:
        raise FrameError(
            f"timestamp sec={short(str(sec), 40)} nsec={short(str(nsec), 40)} is outside 0 .. 2**63 ns "
            "(1970 .. 2262)"
        )
    return stamp


def _ros_stamp(header: Any) -> int:
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return 0
    sec = getattr(stamp, "sec", getattr(stamp, "secs", 0))
    nsec = getattr(stamp, "nanosec", getattr(stamp, "nsecs", getattr(stamp, "nsec", 0)))
    if hasattr(stamp, "to_nsec"):  # genpy-style Time
        return int(stamp.to_nsec())
    return _stamp(sec, nsec)


def _fox_stamp(ts: Any) -> int:
    if ts is None:
        return 0
    sec = getattr(ts, "seconds", getattr(ts, "sec", 0))
    nsec = getattr(ts, "nanos", getattr(ts, "nsec", 0))
    return _stamp(sec, nsec)


def _ros_image(m: Any) -> ImageFields:
    return ImageFields(
        _ros_stamp(m.header),
        str(m.header.frame_id),
        False,
        b64_or_bytes(m.data),
        int(m.width),
        int(m.height),
        str(m.encoding),
        int(m.step),
        bool(m.is_bigendian),
    )


def _ros_compressed(m: Any) -> ImageFields:
    return ImageFields(
        _ros_stamp(m.header), str(m.header.frame_id), True, b64_or_bytes(m.data), encoding=str(m.format)
    )


def _fox_raw(m: Any) -> ImageFields:
    return ImageFields(
        _fox_stamp(getattr(m, "timestamp", None)),
        str(getattr(m, "frame_id", "")),
        False,
        b64_or_bytes(m.data),
        int(m.width),
        int(m.height),
        str(m.encoding),
        int(m.step),
    )


def _fox_compressed(m: Any) -> ImageFields:
    return ImageFields(
        _fox_stamp(getattr(m, "timestamp", None)),
        str(getattr(m, "frame_id", "")),
        True,
        b64_or_bytes(m.data),
        encoding=str(getattr(m, "format", "")),
    )


MESSAGE_TYPES: dict[str, Callable[[Any], ImageFields]] = {
    "sensor_msgs/msg/Image": _ros_image,
    "sensor_msgs/Image": _ros_image,
    "sensor_msgs/msg/CompressedImage": _ros_compressed,
    "sensor_msgs/CompressedImage": _ros_compressed,
    "foxglove.RawImage": _fox_raw,
    "foxglove.CompressedImage": _fox_compressed,
    "foxglove_msgs/msg/RawImage": _fox_raw,
    "foxglove_msgs/msg/CompressedImage": _fox_compressed,
}


def is_image_type(msgtype: str) -> bool:
    return msgtype in MESSAGE_TYPES


# --- pixel encodings -----------------------------------------------------------------------------------

Convert = Callable[[NDArray[Any]], NDArray[np.uint8]]


def _to8(a: NDArray[Any]) -> NDArray[Any]:
    if a.dtype == np.uint8:
        return a
    # 16-bit (depth, mono16): scale the observed range into 8 bits so something is visible.
    lo, hi = float(a.min()), float(a.max())
    return ((a.astype(np.float32) - lo) * (255.0 / max(hi - lo, 1.0))).astype(np.uint8)


@dataclass(frozen=True, slots=True)
class PixelFormat:
    channels: int
    dtype: str  #: numpy dtype of one channel
    to_rgb: Convert
    width_divisor: int = 1  #: packed formats (yuv422: 2 bytes per pixel as 1 "channel" pair)
    even_width: bool = False  #: 4:2:2 packing: two pixels share their chroma


def _cvt(code: int) -> Convert:
    return lambda a: np.ascontiguousarray(cv2.cvtColor(_to8(a), code))


PIXEL_FORMATS: dict[str, PixelFormat] = {
    "rgb8": PixelFormat(3, "u1", lambda a: np.ascontiguousarray(a)),
    "bgr8": PixelFormat(3, "u1", _cvt(cv2.COLOR_BGR2RGB)),
    "rgba8": PixelFormat(4, "u1", _cvt(cv2.COLOR_RGBA2RGB)),
    "bgra8": PixelFormat(4, "u1", _cvt(cv2.COLOR_BGRA2RGB)),
    "mono8": PixelFormat(1, "u1", _cvt(cv2.COLOR_GRAY2RGB)),
    "8UC1": PixelFormat(1, "u1", _cvt(cv2.COLOR_GRAY2RGB)),
    "8UC3": PixelFormat(3, "u1", _cvt(cv2.COLOR_BGR2RGB)),
    "mono16": PixelFormat(1, "u2", _cvt(cv2.COLOR_GRAY2RGB)),
    "16UC1": PixelFormat(1, "u2", _cvt(cv2.COLOR_GRAY2RGB)),
    # OpenCV names Bayer patterns by the second row's first two pixels: ROS rggb is OpenCV BG.
    "bayer_rggb8": PixelFormat(1, "u1", _cvt(cv2.COLOR_BayerBG2RGB)),
    "bayer_bggr8": PixelFormat(1, "u1", _cvt(cv2.COLOR_BayerRG2RGB)),
    "bayer_gbrg8": PixelFormat(1, "u1", _cvt(cv2.COLOR_BayerGR2RGB)),
    "bayer_grbg8": PixelFormat(1, "u1", _cvt(cv2.COLOR_BayerGB2RGB)),
    "yuv422": PixelFormat(2, "u1", _cvt(cv2.COLOR_YUV2RGB_UYVY), even_width=True),
    "uyvy": PixelFormat(2, "u1", _cvt(cv2.COLOR_YUV2RGB_UYVY), even_width=True),
    "yuyv": PixelFormat(2, "u1", _cvt(cv2.COLOR_YUV2RGB_YUYV), even_width=True),
    "yuv422_yuy2": PixelFormat(2, "u1", _cvt(cv2.COLOR_YUV2RGB_YUYV), even_width=True),
}


def decode_pixels(f: ImageFields) -> NDArray[np.uint8]:
    """Raw pixels → RGB uint8, with step and endianness; every mismatch is a :class:`FrameError`."""
    fmt = PIXEL_FORMATS.get(f.encoding.lower() if f.encoding.lower() in PIXEL_FORMATS else f.encoding)
    if fmt is None:
        raise FrameError(
            f"unsupported pixel encoding {short(repr(f.encoding), 60)}; supported: {', '.join(PIXEL_FORMATS)}"
        )
    check_size(f.width, f.height)
    if fmt.even_width and f.width % 2:
        raise FrameError(
            f"{f.encoding} packs two pixels in four bytes: its width must be even, got {f.width}"
        )
    itemsize = np.dtype(fmt.dtype).itemsize
    row = f.width * fmt.channels * itemsize
    step = f.step or row
    if step < row:
        raise FrameError(f"step {step} is less than width x bytes per pixel = {row} for {f.encoding}")
    if len(f.data) < step * (f.height - 1) + row:
        raise FrameError(
            f"data length {len(f.data)} does not match step x height = {step} x {f.height} "
            f"= {step * f.height} for {f.width}x{f.height} {f.encoding}"
        )
    dtype = np.dtype(fmt.dtype).newbyteorder(">" if f.big_endian else "<")
    buf = np.frombuffer(f.data, dtype=np.uint8, count=step * (f.height - 1) + row)
    rows = np.lib.stride_tricks.as_strided(buf, shape=(f.height, row), strides=(step, 1))
    pixels = np.ascontiguousarray(rows).view(dtype).reshape(f.height, f.width, fmt.channels)
    if fmt.channels == 1:
        pixels = pixels[:, :, 0]
    if dtype.byteorder == ">":
        pixels = pixels.astype(pixels.dtype.newbyteorder("="))
    return fmt.to_rgb(pixels)


#: depth encodings: numpy dtype and the factor to metres (REP 118: 16UC1 millimetres, 32FC1 metres)
DEPTH_FORMATS: dict[str, tuple[str, float]] = {
    "16UC1": ("u2", 0.001),
    "mono16": ("u2", 0.001),
    "32FC1": ("f4", 1.0),
}


@dataclass(frozen=True, slots=True)
class DepthFrame:
    """A depth image in metres; 0 where the sensor had no return (NaN, infinities and zeros alike)."""

    depth_m: NDArray[np.float32]  #: (H, W)
    stamp_ns: int
    encoding: str


def decode_depth(f: ImageFields) -> NDArray[np.float32]:
    """A raw depth image → metres, ``(H, W)`` float32, with step and endianness; holes are 0."""
    if f.compressed:
        raise FrameError(
            f"a compressed depth image ({short(repr(f.encoding), 60)}) is not supported; supported: raw "
            f"{', '.join(DEPTH_FORMATS)} (sensor_msgs/Image, foxglove.RawImage)"
        )
    if f.encoding not in DEPTH_FORMATS:
        raise FrameError(
            f"unsupported depth encoding {short(repr(f.encoding), 60)}; supported: {', '.join(DEPTH_FORMATS)}"
        )
    kind, to_m = DEPTH_FORMATS[f.encoding]
    check_size(f.width, f.height, "depth image")
    itemsize = np.dtype(kind).itemsize
    row = f.width * itemsize
    step = f.step or row
    if step < row or len(f.data) < step * (f.height - 1) + row:
        raise FrameError(
            f"depth data of {len(f.data)} bytes (step {step}) does not hold {f.width}x{f.height} {f.encoding}"
        )
    buf = np.frombuffer(f.data, dtype=np.uint8, count=step * (f.height - 1) + row)
    rows = np.lib.stride_tricks.as_strided(buf, shape=(f.height, row), strides=(step, 1))
    dtype = np.dtype(kind).newbyteorder(">" if f.big_endian else "<")
    depth = np.ascontiguousarray(rows).view(dtype).reshape(f.height, f.width).astype(np.float32) * np.float32(
        to_m
    )
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def to_depth_frame(message: RawMessage, decoded: Any) -> DepthFrame:
    f = fields_of(message, decoded)
    stamp = f.stamp_ns if f.stamp_ns > 0 else message.log_time_ns
    return DepthFrame(decode_depth(f), stamp, f.encoding)


def check_size(width: int, height: int, what: str = "image") -> None:
    """Refuse sizes no camera makes before anything is allocated: the pixel and side limits."""
    if width <= 0 or height <= 0:
        raise FrameError(f"{what} size {width}x{height} has no pixels")
    if width * height > MAX_PIXELS:
        raise FrameError(f"{what} size {width}x{height} is over the limit of {MAX_PIXELS} pixels")
    if max(width, height) > MAX_SIDE_PX:
        raise FrameError(f"{what} size {width}x{height}: a side is over the limit of {MAX_SIDE_PX} pixels")


_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", cv2.IMREAD_COLOR)
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """Width and height from the JPEG's frame header (SOF), walking the marker segments; also checks
    that the entropy-coded data is followed by an end-of-image marker (a truncated JPEG has none)."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise FrameError(f"corrupt JPEG: no marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # standalone markers
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _JPEG_SOF:
            if pos + 9 > len(data):
                break
            height, width = struct.unpack_from(">HH", data, pos + 5)
            if data.rfind(b"\xff\xd9", pos) < 0:
                raise FrameError(f"truncated JPEG ({len(data)} bytes): no end-of-image marker")
            return width, height
        if marker in (0xDA, 0xD9):
            break
        pos += 2 + length
    raise FrameError(f"corrupt JPEG ({len(data)} bytes): no frame header before the image data")


def png_size(data: bytes) -> tuple[int, int]:
    """The size the IHDR chunk declares, once every chunk up to an empty IEND is seen to lie within the
    data: a chunk whose length runs past the end would have the decoder allocate what it declares (a
    200-byte PNG made OpenCV take 3.4 GB), and so would one after an IEND that holds data, which
    OpenCV reads past (a 105-byte PNG, 3 GB)."""
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise FrameError(f"corrupt PNG ({len(data)} bytes): no IHDR chunk")
    width, height = struct.unpack_from(">II", data, 16)
    pos = 8
    while True:
        if pos + 12 > len(data):
            raise FrameError(f"truncated PNG ({len(data)} bytes): no IEND chunk")
        (length,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4 : pos + 8]
        if not kind.isalpha():
            raise FrameError(f"corrupt PNG ({len(data)} bytes): no chunk type at byte {pos + 4} ({kind!r})")
        if pos + 12 + length > len(data):
            raise FrameError(
                f"truncated PNG ({len(data)} bytes): the {kind.decode()} chunk at byte {pos} declares "
                f"{length} bytes, {max(len(data) - pos - 12, 0)} remain"
            )
        if kind == b"IEND":
            if length:  # OpenCV reads on past an IEND that holds data, into whatever follows
                raise FrameError(
                    f"corrupt PNG ({len(data)} bytes): the IEND chunk at byte {pos} declares {length} "
                    "bytes (it holds none)"
                )
            return width, height
        pos += 12 + length


#: how far a frame of a given (width, height) may be reduced when it is decoded (1, 2, 4 or 8)
ScaleFor = Callable[[int, int], int]


def decode_compressed(f: ImageFields) -> NDArray[np.uint8]:
    """JPEG or PNG → RGB (see :func:`decode_compressed_checked`)."""
    return decode_compressed_checked(f)[0]


def _decode_jpeg_scaled(data: bytes, width: int, height: int, scale: int) -> NDArray[np.uint8] | None:
    """A strict 1/``scale`` decode (libjpeg-turbo's DCT scaling), or None: damage (the full decode then
    says what it recovered from) or a size that is not the image's divided by ``scale``."""
    import simplejpeg

    try:
        rgb = simplejpeg.decode_jpeg(
            data, colorspace="RGB", min_width=width // scale, min_height=height // scale, min_factor=scale
        )
    except ValueError:
        return None
    return rgb if rgb.shape[:2] == (height // scale, width // scale) else None


def _decode_jpeg(data: bytes) -> tuple[NDArray[np.uint8] | None, str | None]:
    """libjpeg-turbo through simplejpeg, straight to RGB (the same pixels as OpenCV's decoder, faster,
    and it reports damage): strict first; where the decoder only recovered from an error (a
    damaged segment), the lenient decode and the reason; what it cannot decode at all (CMYK, for
    one) goes to OpenCV (None if that fails too)."""
    import simplejpeg

    try:
        return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True), None
    except ValueError as strict_error:
        try:
            return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=False), str(strict_error)
        except ValueError:
            return _opencv_rgb(data), None


def _opencv_rgb(data: bytes) -> NDArray[np.uint8] | None:
    """OpenCV's decoder, straight to RGB where it can (4.10 on): the same pixels as BGR and a channel
    flip, without the copy the flip costs."""
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), _IMREAD_RGB)
    if decoded is None:
        return None
    if _IMREAD_RGB == cv2.IMREAD_COLOR:  # an OpenCV before 4.10: no RGB decoding
        decoded = decoded[:, :, ::-1]
    return np.ascontiguousarray(decoded, dtype=np.uint8)


def decode_compressed_checked(
    f: ImageFields, scale_for: ScaleFor | None = None
) -> tuple[NDArray[np.uint8], str | None, int]:
    """JPEG or PNG → RGB, what the JPEG decoder recovered from (None: nothing) and the scale it was
    decoded at (a JPEG at the 1/s that ``scale_for`` allows for its size, when it decodes cleanly; else
    1); the declared size is checked against the limits before decoding, and a decoded size that differs
    from the declared one is corrupt data."""
    head = f.data[:8]
    if head.startswith(b"\xff\xd8\xff"):
        kind, (width, height) = "JPEG", _jpeg_size(f.data)
    elif head.startswith(PNG_SIGNATURE):
        kind, (width, height) = "PNG", png_size(f.data)
    else:
        raise FrameError(
            f"compressed image is neither JPEG nor PNG (format {short(repr(f.encoding), 60)}, starts with {head!r})"
        )
    check_size(width, height, f"declared {kind}")
    scale = scale_for(width, height) if scale_for is not None and kind == "JPEG" else 1
    if scale > 1:
        reduced = _decode_jpeg_scaled(f.data, width, height, scale)
        if reduced is not None:
            return reduced, None, scale
    rgb, warning = _decode_jpeg(f.data) if kind == "JPEG" else (_opencv_rgb(f.data), None)
    if rgb is None:
        raise FrameError(f"corrupt {kind} data ({len(f.data)} bytes)")
    if rgb.shape[:2] != (height, width):
        raise FrameError(
            f"corrupt {kind}: declares {width}x{height}, decodes to {rgb.shape[1]}x{rgb.shape[0]}"
        )
    return rgb, warning, 1


def fields_of(message: RawMessage, decoded: Any) -> ImageFields:
    adapter = MESSAGE_TYPES.get(message.channel.msgtype)
    if adapter is None:
        raise FrameError(
            f"unsupported message type {short(repr(message.channel.msgtype), 80)}; supported: {', '.join(MESSAGE_TYPES)}"
        )
    try:
        return adapter(decoded)
    except (AttributeError, TypeError, ValueError, OverflowError) as err:
        raise FrameError(
            f"malformed {short(message.channel.msgtype, 80)} message: {short(str(err))}"
        ) from err


def to_frame(message: RawMessage, decoded: Any, scale_for: ScaleFor | None = None) -> Frame:
    """A decoded image message → a :class:`Frame` (RGB, stamp, frame id); a JPEG at the reduced scale
    ``scale_for`` allows for its size (None: the full size)."""
    f = fields_of(message, decoded)
    if f.compressed:
        rgb, warning, scale = decode_compressed_checked(f, scale_for)
    else:
        rgb, warning, scale = decode_pixels(f), None, 1
    stamp = f.stamp_ns if f.stamp_ns > 0 else message.log_time_ns
    return Frame(
        rgb, stamp, f.frame_id, message.channel.topic, message.log_time_ns, f.encoding, warning, scale
    )
