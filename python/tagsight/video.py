"""Frame sources and sinks: video files (PyAV), single images and folders of images (Pillow).

Frames are HxWx3 ``uint8`` BGR arrays (OpenCV's order, what :func:`tagsight.detect` takes).

* :func:`open_source` opens a video file, an image, or a folder of images (sorted by name) and returns a
  :class:`FrameSource`: iterate it for :class:`Frame` objects (``index``, ``time`` in seconds,
  ``image``). A truncated or corrupt video yields the frames that decode, then warns once and stops.
* :func:`open_sink` opens an output: an H.264 mp4 (libx264, yuv420p; yuv444p when the size is odd, since
  4:2:0 needs even sizes), an image file (one frame), a ``%d`` pattern of numbered images, or (asked for
  explicitly) a folder of numbered PNGs. Use it as a context manager: the file is finalised even when the
  run is interrupted. The mp4 is created at the first frame and written *fragmented* (a fragment per key
  frame, a key frame every 2 s), so even a killed run leaves a file that plays up to the last fragment;
  images are written to a temporary name and renamed when complete.

Robustness: only regular files are read (a FIFO, device or folder is refused without blocking); a video is
handed to FFmpeg as a file object (its name is never parsed as a URL or protocol) and opened only by the
demuxers of real container formats (:data:`VIDEO_DEMUXERS`: no playlists, concat lists or devices); images
and video frames above the pixel cap (:func:`tagsight.files.max_pixels`, 64 Mpx by default,
``$TAGSIGHT_MAX_PIXELS``) are refused from their header, before decoding. A failed write (disk full, file
size limit) raises :class:`tagsight.files.WriteError` naming the file, and the sink writes nothing more.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import pathlib
import sys
import warnings
from typing import Iterator

import numpy as np

from . import files as _files

__all__ = [
    "Frame",
    "FrameSource",
    "FrameSink",
    "open_source",
    "open_sink",
    "read_image",
    "write_image",
    "VIDEO_EXTENSIONS",
    "IMAGE_EXTENSIONS",
    "TruncatedVideoWarning",
    "prefetch",
    "ThreadedSink",
    "VIDEO_DEMUXERS",
    "output_kind",
    "check_fps",
    "MIN_FPS",
    "MAX_FPS",
    "X264_PRESETS",
    "count_frames",
]

VIDEO_EXTENSIONS = {".mp4", ".m4v", ".mov", ".mkv", ".avi", ".webm", ".mpg", ".mpeg", ".ts", ".wmv", ".flv"}
IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm"}


class TruncatedVideoWarning(UserWarning):
    """A video stopped decoding before its end (cut off or corrupt); the frames before were delivered."""


@dataclasses.dataclass
class Frame:
    index: int
    """0-based position in the source."""
    time: float
    """Presentation time in seconds (from the container's timestamps; index / fps otherwise)."""
    image: "np.ndarray | YuvImage"
    """HxWx3 uint8 BGR (a :class:`YuvImage` from sources opened with ``yuv=True``)."""


class YuvImage:
    """A decoded video frame kept as the decoder gave it: 8-bit YUV 4:2:0, one contiguous I420 buffer
    (Y, then U, then V), with its colour matrix and range.

    ``tagsight ar`` keeps frames like this from decoder to encoder: the detector reads :attr:`gray` (the
    luma, no colour conversion), and drawing converts only the region it draws on to BGR and back
    (:meth:`bgr` / :meth:`put_bgr`, in Rust: ``tagsight::color``), so most pixels are never converted
    — a 1080p frame costs about 8 ms of CPU less than a BGR round trip through FFmpeg's swscale.
    """

    __slots__ = ("data", "width", "height", "matrix", "full_range", "_gray")

    def __init__(self, data: np.ndarray, width: int, height: int, matrix: str = "bt601", full_range: bool = False):
        w, h = int(width), int(height)
        if w % 2 or h % 2:
            raise ValueError(f"a YuvImage needs even sizes, got {w}x{h}")
        if not isinstance(data, np.ndarray) or data.dtype != np.uint8 or data.size != w * h * 3 // 2:
            raise ValueError(f"a {w}x{h} I420 frame is a uint8 array of {w * h * 3 // 2} bytes")
        if matrix not in ("bt601", "bt709"):
            raise ValueError(f"matrix must be 'bt601' or 'bt709', got {matrix!r}")
        self.data = np.ascontiguousarray(data).reshape(h * 3 // 2, w)
        self.width, self.height, self.matrix, self.full_range = w, h, matrix, bool(full_range)
        self._gray = None

    @property
    def shape(self) -> tuple:
        """(height, width, 3): the shape of the BGR image it stands for."""
        return (self.height, self.width, 3)

    @property
    def y(self) -> np.ndarray:
        return _i420_planes(self.data, self.width, self.height)[0]

    @property
    def u(self) -> np.ndarray:
        return _i420_planes(self.data, self.width, self.height)[1]

    @property
    def v(self) -> np.ndarray:
        return _i420_planes(self.data, self.width, self.height)[2]

    def _region(self, box) -> tuple:
        """Views of the Y, U and V planes over ``box`` = (x0, y0, x1, y1) (even coordinates)."""
        x0, y0, x1, y1 = box
        y, u, v = _i420_planes(self.data, self.width, self.height)
        half = (slice(y0 // 2, y1 // 2), slice(x0 // 2, x1 // 2))
        return y[y0:y1, x0:x1], u[half], v[half]

    @property
    def gray(self) -> np.ndarray:
        """The frame in gray, 0..255 (the luma; limited-range luma stretched to full range)."""
        if self._gray is None:
            from . import _core

            self._gray = self.y if self.full_range else _core.luma_to_gray(self.y)
        return self._gray

    def bgr(self, box=None) -> np.ndarray:
        """The frame (or the region ``box`` = (x0, y0, x1, y1), even coordinates) in BGR, a new array."""
        from . import _core

        planes = self._region((0, 0, self.width, self.height) if box is None else box)
        return _core.yuv420_to_bgr(*planes, self.matrix, self.full_range)

    def put_bgr(self, box, image: np.ndarray) -> None:
        """Writes the BGR ``image`` into the region ``box`` = (x0, y0, x1, y1) (even coordinates, the
        image's size), converted back to YUV (chroma: the 2x2 mean)."""
        from . import _core

        x0, y0, x1, y1 = box
        w, h = x1 - x0, y1 - y0
        if x0 % 2 or y0 % 2 or w % 2 or h % 2 or image.shape[:2] != (h, w):
            raise ValueError(f"box {box} must have even corners and the image's size {image.shape[:2]}")
        new = _i420_planes(_core.bgr_to_yuv420(image, self.matrix, self.full_range), w, h)
        for dst, src in zip(self._region(box), new):
            dst[...] = src
        self._gray = None

    def copy(self) -> "YuvImage":
        return YuvImage(self.data.copy(), self.width, self.height, self.matrix, self.full_range)

    def __repr__(self) -> str:
        return f"YuvImage({self.width}x{self.height}, {self.matrix}, {'full' if self.full_range else 'limited'} range)"


def _i420_planes(buf: np.ndarray, w: int, h: int) -> tuple:
    """Views of the Y (h, w), U and V (h/2, w/2) planes of a contiguous I420 buffer of an even-sized frame."""
    flat = buf.reshape(-1)
    n = (h // 2) * (w // 2)
    return (flat[: w * h].reshape(h, w), flat[w * h: w * h + n].reshape(h // 2, w // 2),
            flat[w * h + n: w * h + 2 * n].reshape(h // 2, w // 2))


def yuv_image(frame) -> "YuvImage | None":
    """The :class:`YuvImage` of a decoded PyAV frame, or None when it is not 8-bit 4:2:0 of even size
    (those go through swscale to BGR)."""
    f = frame
    fmt = f.format.name
    if fmt not in ("yuv420p", "yuvj420p") or f.width % 2 or f.height % 2:
        return None
    # AVColorSpace: 1 = BT.709; 5, 6 = BT.601; 2 = unspecified (FFmpeg's swscale takes BT.601, so do we).
    cs = getattr(f, "colorspace", 2)
    if cs not in (1, 2, 5, 6):
        return None
    # AVColorRange: 2 = full ("JPEG"); the yuvj formats are full range by definition.
    full = fmt == "yuvj420p" or getattr(f, "color_range", 0) == 2
    return YuvImage(f.to_ndarray(format=fmt).reshape(-1), f.width, f.height,
                    "bt709" if cs == 1 else "bt601", full)


def _pillow_bomb_message(p: str, e: Exception, cap: int) -> str:
    import re

    m = re.search(r"\((\d+) pixels\)", str(e))
    size = f"{int(m.group(1)) / 1e6:.1f} Mpx" if m else "too many pixels"
    return (f"{p}: image claims {size}, over the size cap of {cap} pixels ({cap / 1e6:.1f} Mpx) and Pillow's "
            "decompression-bomb limit; refused before decoding")


def read_image(path, max_pixels: int | None = None, keep_alpha: bool = False, what: str = "") -> np.ndarray:
    """Reads an image file as HxWx3 uint8 BGR (``keep_alpha``: HxWx4 BGRA when the file has transparency).
    The one image reader of the package. Raises FileNotFoundError / ValueError naming the file when it
    cannot: not a regular file (FIFOs, devices and folders are refused without blocking), not an image, or
    larger than the pixel cap (``max_pixels``, default :func:`tagsight.files.max_pixels`: 64 Mpx or
    ``$TAGSIGHT_MAX_PIXELS``) — the size is read from the header, before anything is decoded (Pillow's own
    decompression-bomb warning is not shown: the cap decides). ``what`` names the file's role in the
    messages ("template /x/logo.png: ...")."""
    from PIL import Image, UnidentifiedImageError

    path = os.fspath(path)
    label = f"{what} {path}" if what else path
    cap = _files.max_pixels(max_pixels)
    f = _files.open_regular(path, what)
    try:
        with f, warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(f) as im:
                _files.check_pixels(im.size[0], im.size[1], label, "image", cap)
                im.load()
                alpha = keep_alpha and ("A" in im.getbands() or "transparency" in im.info)
                a = np.asarray(im.convert("RGBA" if alpha else "RGB"), dtype=np.uint8)
    except Image.DecompressionBombError as e:
        raise ValueError(_pillow_bomb_message(label, e, cap)) from None
    except UnidentifiedImageError:
        raise ValueError(f"{label}: cannot read image (not in a format Pillow reads)") from None
    except (OSError, SyntaxError, EOFError) as e:
        raise ValueError(f"{label}: cannot read image ({e.__class__.__name__}: {e})") from None
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"{label}: cannot read image (unexpected pixel layout {a.shape})")
    return np.ascontiguousarray(a[:, :, [2, 1, 0, 3]] if a.shape[2] == 4 else a[:, :, ::-1])


def write_image(path, image: np.ndarray) -> None:
    """Writes an HxW gray or HxWx3 BGR uint8 image; the format follows the extension. The file is written
    under a temporary name in its folder and renamed when complete (an existing file is replaced only by a
    whole new one). Raises ValueError on a bad array or format, :class:`tagsight.files.WriteError` (an
    OSError naming the path) when it cannot be written."""
    from PIL import Image

    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3)):
        raise ValueError(f"write_image needs HxW or HxWx3 uint8, got {a.dtype} {a.shape}")
    if a.ndim == 3 and a.shape[2] == 3:
        a = a[:, :, ::-1]
    elif a.ndim == 3:
        a = a[:, :, 0]
    p = os.fspath(path)
    im = Image.fromarray(np.ascontiguousarray(a))
    ext = pathlib.Path(p).suffix.lower()
    fmt = Image.registered_extensions().get(ext)
    if fmt is None:
        raise ValueError(f"{p}: cannot write image (unknown image extension {ext!r})")
    with _files.atomic_path(p, "image") as tmp:
        try:
            im.save(tmp, format=fmt)
        except (ValueError, KeyError) as e:
            raise ValueError(f"{p}: cannot write image ({e})") from None


def _warn(message: str) -> None:
    warnings.warn(message, TruncatedVideoWarning, stacklevel=3)


class _Closeable:
    """close() (nothing by default) and the context-manager protocol around it."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FrameSource(_Closeable):
    """An iterable of :class:`Frame`. Attributes: ``path``, ``kind`` ("video", "image", "folder"),
    ``width``, ``height``, ``fps``, ``frame_count`` (``None`` when the container does not say)."""

    kind: str = ""

    def __init__(self, path, width: int, height: int, fps: float, frame_count: int | None):
        self.path = os.fspath(path)
        self.width = int(width)
        self.height = int(height)
        self.fps = float(fps)
        self.frame_count = frame_count
        self.frames_read = 0
        self.truncated = False
        self.bit_rate: int | None = None
        """The input's bit rate in bits/s when the container says (videos), else None."""

    def __iter__(self) -> Iterator[Frame]:  # pragma: no cover - overridden
        raise NotImplementedError

    def __repr__(self):
        return (f"<{type(self).__name__} {self.kind} {self.path!r} {self.width}x{self.height} "
                f"@{self.fps:g} fps, {self.frame_count} frames>")


# The demuxers a video input may be opened with: container formats that hold their own media. Formats that
# make FFmpeg open other files or devices (HLS/DASH playlists, concat lists, image sequences, devices, network
# protocols) are not among them. Each entry matches a demuxer name (FFmpeg's "mov,mp4,m4a,3gp,3g2,mj2" etc.).
VIDEO_DEMUXERS = ("mov", "matroska", "webm", "avi", "mpegts", "mpeg", "flv", "asf", "h264", "hevc", "m4v",
                  "ivf", "mjpeg", "yuv4mpegpipe", "ogg", "nut", "mxf", "rm", "dv")


def _sniff_refused(head: bytes) -> str | None:
    """A clear reason when the first bytes show a list of other files rather than a video."""
    h = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if h.startswith(b"#EXTM3U") or h.startswith(b"#EXT-X"):
        return "is an HLS playlist (m3u8)"
    if h.startswith(b"ffconcat"):
        return "is an FFmpeg concat list"
    if h.startswith(b"<?xml") and b"<MPD" in head:
        return "is a DASH manifest"
    return None


class _VideoSource(FrameSource):
    kind = "video"

    def __init__(self, path, threads: bool = True, max_pixels: int | None = None, yuv: bool = False):
        import av

        self.yuv = bool(yuv)
        p = os.fspath(path)
        cap = _files.max_pixels(max_pixels)
        # Opened by us (a regular file only) and handed to FFmpeg as a file object: the path is never read as
        # a URL or protocol ("concat:", "pipe:", devices), and only real container formats are probed.
        self._file = _files.open_regular(p)
        try:
            head = self._file.read(512)
            self._file.seek(0)
            why = _sniff_refused(head)
            if why:
                raise ValueError(f"{p}: {why}; lists of other files are not opened (give the video file itself)")
            try:
                self._container = av.open(self._file, "r", container_options={
                    "format_whitelist": ",".join(VIDEO_DEMUXERS), "protocol_whitelist": "file"})
            except av.FFmpegError as e:
                if getattr(e, "errno", None) == 22:  # EINVAL: no allowed demuxer recognised it
                    raise ValueError(f"{p}: not a video file tagsight reads (container formats: mp4/mov, mkv/webm, "
                                     "avi, mpeg-ts/ps, flv, asf/wmv, ogg, raw h264/hevc)") from None
                raise ValueError(f"{p}: cannot read video ({_av_message(e)})") from None
        except BaseException:
            self._file.close()
            raise
        if not self._container.streams.video:
            self.close()
            raise ValueError(f"{p}: no video stream in the file")
        st = self._container.streams.video[0]
        if threads:
            st.thread_type = "AUTO"
        self._stream = st
        cc = st.codec_context
        rate = st.average_rate or st.base_rate or st.guessed_rate
        fps = float(rate) if rate else 30.0
        if not (fps > 0 and np.isfinite(fps)):
            fps = 30.0
        count = st.frames or None
        if not cc.width or not cc.height:
            self.close()
            raise ValueError(f"{p}: video stream has no frame size (corrupt header?)")
        try:
            _files.check_pixels(cc.width, cc.height, p, "video frame", cap)
        except ValueError:
            self.close()
            raise
        super().__init__(p, cc.width, cc.height, fps, count)
        br = st.bit_rate or self._container.bit_rate
        self.bit_rate = int(br) if br and br > 0 else None

    def __iter__(self) -> Iterator[Frame]:
        import av

        t0 = None
        i = 0
        try:
            it = self._container.decode(self._stream)
            while True:
                try:
                    f = next(it)
                except StopIteration:
                    break
                except (av.FFmpegError, ValueError) as e:
                    self.truncated = True
                    _warn(f"{self.path}: video is truncated or corrupt after {i} frames "
                          f"({_av_message(e)}); stopping there")
                    break
                if f.width != self.width or f.height != self.height:
                    self.truncated = True
                    _warn(f"{self.path}: frame {i} changes size to {f.width}x{f.height}; stopping there")
                    break
                if f.time is not None:
                    if t0 is None:
                        t0 = f.time
                    t = f.time - t0
                else:
                    t = i / self.fps
                img = yuv_image(f) if self.yuv else None
                if img is None:
                    img = f.to_ndarray(format="bgr24")
                self.frames_read = i + 1
                yield Frame(i, float(t), img)
                i += 1
        finally:
            pass
        if not self.truncated:
            expected = self.frame_count
            if not expected:
                # Fragmented files have no frame count; their fragment index still gives the duration.
                st = self._stream
                if st.duration and st.time_base:
                    expected = int(round(float(st.duration * st.time_base) * self.fps))
            if expected and i < expected - 1:
                # The container promised more frames than the stream held: the file was cut off (the
                # threaded decoder drops a partial last packet silently).
                self.truncated = True
                _warn(f"{self.path}: video ends after {i} of {expected} frames (truncated?)")

    def close(self) -> None:
        try:
            self._container.close()
        except Exception:  # noqa: BLE001 - closing a broken container must not mask the real error
            pass
        self._file.close()


def _av_message(e: Exception) -> str:
    s = getattr(e, "strerror", None) or str(e)
    s = str(s).strip().splitlines()[0] if str(s).strip() else e.__class__.__name__
    return s


def count_frames(path) -> int:
    """The frames a video file holds as written (whole packets of its first video stream, demuxed without
    decoding, up to the first one cut off): after a failed write, how much of it a player will show. 0 when
    it cannot be read."""
    import av

    try:
        src = _VideoSource(path, threads=False)
    except (ValueError, OSError):
        return 0
    n = 0
    try:
        for pkt in src._container.demux(src._stream):
            if pkt.is_corrupt:  # cut off by the failed write: a player stops before it
                break
            if pkt.size:
                n += 1
    except (av.FFmpegError, ValueError, OSError):
        pass
    finally:
        src.close()
    return n


class _ImageListSource(FrameSource):
    def __init__(self, path, files: list[pathlib.Path], fps: float, kind: str, max_pixels: int | None = None):
        self.kind = kind
        self._files = files
        self._max_pixels = max_pixels
        first = read_image(files[0], max_pixels)
        self._first = first
        super().__init__(path, first.shape[1], first.shape[0], fps, len(files))

    def __iter__(self) -> Iterator[Frame]:
        for i, f in enumerate(self._files):
            if i == 0 and self._first is not None:
                img = self._first
            else:
                img = read_image(f, self._max_pixels)
            if img.shape[:2] != (self.height, self.width):
                raise ValueError(f"{f}: size {img.shape[1]}x{img.shape[0]} differs from the first frame's "
                                 f"{self.width}x{self.height}")
            self.frames_read = i + 1
            yield Frame(i, i / self.fps, img)


MIN_FPS, MAX_FPS = 0.01, 1000.0
"""The frame rates tagsight reads images at and writes videos with."""


def check_fps(fps, what: str = "fps") -> float:
    """``fps`` as a float when it is a finite number in [MIN_FPS, MAX_FPS], else ValueError."""
    try:
        v = float(fps)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {fps!r}") from None
    if not (MIN_FPS <= v <= MAX_FPS):
        raise ValueError(f"{what} must be in [{MIN_FPS:g}, {MAX_FPS:g}] frames per second, got {fps!r}")
    return v


def open_source(path, fps: float | None = None, threads: bool = True, max_pixels: int | None = None,
                yuv: bool = False) -> FrameSource:
    """Opens a video file, an image file or a folder of images (sorted by file name) as frames.

    ``fps`` sets the frame rate of image inputs (default 30; a video's own rate is kept).
    ``max_pixels`` caps the frame size (default :func:`tagsight.files.max_pixels`), checked from the header.
    Only regular files are opened, and videos only in container formats that hold their own media
    (:data:`VIDEO_DEMUXERS`; playlists, concat lists and devices are refused).
    ``yuv``: a video's 8-bit 4:2:0 frames come as :class:`YuvImage` (the decoder's pixels, unconverted;
    other pixel formats and images still come as BGR arrays).
    Raises FileNotFoundError / ValueError with the path when the input cannot be read.
    """
    p = pathlib.Path(os.fspath(path))
    if fps is not None:
        fps = check_fps(fps)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise ValueError(f"{p}: folder holds no images ({', '.join(sorted(IMAGE_EXTENSIONS))})")
        return _ImageListSource(p, files, fps or 30.0, "folder", max_pixels)
    if p.suffix.lower() in IMAGE_EXTENSIONS:
        return _ImageListSource(p, [p], fps or 30.0, "image", max_pixels)
    return _VideoSource(p, threads=threads, max_pixels=max_pixels, yuv=yuv)


class FrameSink(_Closeable):
    """Where output frames go. ``write(image)``, ``close()``; a context manager. ``frames_written``: the
    frames accepted so far (after a failed write: those before it)."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self.frames_written = 0

    def write(self, image: np.ndarray) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


def _check_frame(image: np.ndarray, size=None) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"frames must be HxWx3 uint8 BGR, got {a.dtype} {a.shape}")
    if size is not None and (a.shape[1], a.shape[0]) != size:
        raise ValueError(f"frame size {a.shape[1]}x{a.shape[0]} differs from the video's {size[0]}x{size[1]}")
    return a


class _GuardedFile:
    """The output file FFmpeg writes the video through (a Python file object, so FFmpeg never parses the
    path). A failed write is recorded, not handed to FFmpeg: the muxer always sees success (its state stays
    sound — a muxer that saw a failed write crashes when written to again), and the sink checks ``error``
    after every call into FFmpeg and stops there. Once failed or closed, writes are dropped."""

    def __init__(self, path: str):
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(path, flags, 0o666)
        except OSError as e:
            raise _files.WriteError(e.errno, f"{path}: cannot create video ({e.strerror or e})") from None
        try:
            import stat

            mode = os.fstat(fd).st_mode
            if not (stat.S_ISREG(mode) or stat.S_ISCHR(mode)):
                raise _files.WriteError(errno.EINVAL, f"{path}: is a {_files.file_kind(mode)}; outputs must be "
                                                      "regular files")
            if hasattr(os, "set_blocking"):
                os.set_blocking(fd, True)
            self._f = os.fdopen(fd, "wb", buffering=0)
        except BaseException:
            os.close(fd)
            raise
        self.name = path
        self.error: OSError | None = None
        self.closed = False

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        try:
            return self._f.seekable()
        except (OSError, ValueError):
            return False

    def write(self, data) -> int:
        n = len(data)
        if self.error is not None or self.closed:
            return n
        view = memoryview(data)
        done = 0
        try:
            while done < n:
                k = self._f.write(view[done:])
                if not k:
                    raise OSError(errno.EIO, "the file accepted no bytes")
                done += k
        except OSError as e:
            self.error = e
        return n

    def seek(self, offset: int, whence: int = 0) -> int:
        if self.error is not None or self.closed:
            return 0
        try:
            return self._f.seek(offset, whence)
        except OSError as e:
            self.error = e
            return 0

    def tell(self) -> int:
        if self.error is not None or self.closed:
            return 0
        try:
            return self._f.tell()
        except OSError as e:
            self.error = e
            return 0

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._f.close()
        except OSError as e:
            if self.error is None:
                self.error = e


X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow",
                "placebo")


class _VideoSink(FrameSink):
    """H.264 video. Created at the first frame (so an existing file is not touched before there is
    something to write). A write error (disk full, file size limit, I/O error) raises
    :class:`tagsight.files.WriteError` naming the file; the sink is then *broken*: nothing more is written
    and ``close()`` only releases it (no flush into the failed file)."""

    def __init__(self, path, fps: float, preset: str = "ultrafast", crf: int | None = None, codec: str = "libx264",
                 threads: int = 0, fragmented: bool = True, max_bitrate: int | None = None):
        super().__init__(path)
        self.fps = check_fps(fps)
        if preset not in X264_PRESETS:
            raise ValueError(f"preset must be one of {', '.join(X264_PRESETS)}, got {preset!r}")
        if crf is not None and (isinstance(crf, bool) or not isinstance(crf, (int, np.integer)) or not 0 <= crf <= 51):
            raise ValueError(f"crf must be an integer 0..51, got {crf!r}")
        if max_bitrate is not None and not (isinstance(max_bitrate, (int, np.integer)) and max_bitrate > 0):
            raise ValueError(f"max_bitrate must be a positive number of bits/s, got {max_bitrate!r}")
        self.preset = preset
        self.crf = crf
        self.max_bitrate = None if max_bitrate is None else int(max_bitrate)
        self.codec = codec
        self.threads = threads
        self.fragmented = fragmented
        self.broken = False
        self._container = None
        self._file: _GuardedFile | None = None
        self._stream = None
        self._size = None
        self._pix_fmt = None
        self._colour = ("bt601", False)

    def encoder_options(self) -> dict:
        """The libx264 options used: the preset, and CRF 23 (or ``crf``); with ``max_bitrate`` (and no
        explicit ``crf``) the rate is capped there (VBV, a 2-second buffer), so a re-encoded video stays near
        its input's size."""
        opts = {"preset": self.preset, "crf": str(23 if self.crf is None else int(self.crf))}
        if self.max_bitrate and self.crf is None:
            kbps = max(1, int(round(self.max_bitrate / 1000)))
            opts.update(maxrate=f"{kbps}k", bufsize=f"{2 * kbps}k")
        return opts

    def _io_open(self, url: str, flags: int, options: dict):
        """FFmpeg asks to open another file: only the output itself, for reading back (``+faststart`` moves
        the index to the front at the end); anything else is refused."""
        if url == self.path and not flags & 2:  # AVIO_FLAG_WRITE
            return _files.open_regular(self.path, "video output")
        raise PermissionError(errno.EACCES, f"{self.path}: FFmpeg asked to open {url!r}; refused")

    def _fail(self, e: OSError) -> None:
        self.broken = True
        msg = e.strerror or str(e) or e.__class__.__name__
        raise _files.WriteError(e.errno, f"{self.path}: cannot write video ({msg})") from None

    def _check_file(self) -> None:
        if self._file is not None and self._file.error is not None:
            self._fail(self._file.error)

    def _open(self, w: int, h: int, colour=("bt601", False)) -> None:
        import av
        from fractions import Fraction

        pathlib.Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        ext = pathlib.Path(self.path).suffix.lower()
        fmt = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "matroska", ".webm": "webm", ".avi": "avi",
               ".mpg": "mpeg", ".mpeg": "mpeg", ".ts": "mpegts", ".wmv": "asf", ".flv": "flv"}.get(ext, "mp4")
        opts = {}
        if fmt in ("mp4", "mov"):
            opts["movflags"] = "frag_keyframe+empty_moov+default_base_moof" if self.fragmented else "+faststart"
        if self.fragmented:
            # Hand every fragment to the OS as soon as it is complete (not when the I/O buffer fills).
            opts["flush_packets"] = "1"
        self._file = _GuardedFile(self.path)
        try:
            self._container = av.open(self._file, "w", format=fmt, container_options=opts, io_open=self._io_open)
        except (av.FFmpegError, OSError, ValueError) as e:
            self._file.close()
            self.broken = True
            raise _files.WriteError(errno.EIO, f"{self.path}: cannot create video ({_av_message(e)})") from None
        rate = Fraction(self.fps).limit_denominator(1001)
        codec = self.codec
        if codec == "libx264" and "libx264" not in av.codecs_available:
            codec = "h264" if "h264" in av.codecs_available else "mpeg4"
        st = self._container.add_stream(codec, rate=rate)
        st.width, st.height = w, h
        self._tb = Fraction(1, 1) / rate
        st.codec_context.time_base = self._tb
        # 4:2:0 subsampling needs even sizes; odd sizes keep full chroma so the size stays exact.
        self._pix_fmt = "yuv420p" if (w % 2 == 0 and h % 2 == 0) or codec != "libx264" else "yuv444p"
        st.pix_fmt = self._pix_fmt
        if codec == "libx264":
            st.options = self.encoder_options()
        st.codec_context.gop_size = max(1, int(round(2 * self.fps)))
        # Say what the pixels are (BT.601 limited range unless the input's own frames say otherwise), so
        # players do not guess BT.709 for HD sizes.
        self._colour = colour if self._pix_fmt == "yuv420p" else ("bt601", False)
        cs = 1 if self._colour[0] == "bt709" else 6
        for attr, val in (("colorspace", cs), ("color_range", 2 if self._colour[1] else 1), ("color_primaries", cs),
                          ("color_trc", cs)):
            try:
                setattr(st.codec_context, attr, val)
            except (AttributeError, TypeError, ValueError):
                pass
        st.thread_type = "AUTO"
        if self.threads:
            st.thread_count = self.threads
        self._stream = st
        self._size = (w, h)

    def write(self, image) -> None:
        import av

        if self.broken:
            raise _files.WriteError(errno.EIO, f"{self.path}: the video could not be written earlier; "
                                               f"{self.frames_written} frames were accepted")
        yuv = image if isinstance(image, YuvImage) else None
        if yuv is None:
            a = _check_frame(image, self._size)
            w, h = a.shape[1], a.shape[0]
        else:
            w, h = yuv.width, yuv.height
            if self._size is not None and (w, h) != self._size:
                raise ValueError(f"frame size {w}x{h} differs from the video's {self._size[0]}x{self._size[1]}")
        if self._container is None:
            self._open(w, h, (yuv.matrix, yuv.full_range) if yuv is not None else ("bt601", False))
        if yuv is not None and self._pix_fmt == "yuv420p" and (yuv.matrix, yuv.full_range) == self._colour:
            vf = av.VideoFrame.from_numpy_buffer(yuv.data, format="yuv420p")  # the decoder's pixels, as they are
        else:
            a = yuv.bgr() if yuv is not None else np.ascontiguousarray(a)
            if self._pix_fmt == "yuv420p" and self._colour != ("bt601", False):
                from . import _core

                vf = av.VideoFrame.from_numpy_buffer(
                    _core.bgr_to_yuv420(a, *self._colour).reshape(h * 3 // 2, w), format="yuv420p")
            else:
                # Zero-copy view of the frame, converted by swscale (BT.601 limited, what the metadata says).
                vf = av.VideoFrame.from_numpy_buffer(a, format="bgr24").reformat(format=self._pix_fmt)
        vf.pts = self.frames_written
        vf.time_base = self._tb
        try:
            for pkt in self._stream.encode(vf):
                self._container.mux(pkt)
                self._check_file()
        except av.FFmpegError as e:
            self._check_file()  # a write error shows as itself
            self._fail(OSError(getattr(e, "errno", None) or errno.EIO, _av_message(e)))
        self._check_file()
        self.frames_written += 1

    def _release(self) -> None:
        """Drops the container without writing anything more (the file first: FFmpeg then skips the
        trailer, which would write into the failed file)."""
        c, self._container = self._container, None
        if self._file is not None:
            self._file.close()
        if c is not None:
            try:
                c.close()
            except Exception:  # noqa: BLE001 - releasing a failed container must not mask the real error
                pass

    def close(self) -> None:
        import av

        if self._container is None:
            if self._file is not None:
                self._file.close()
            return
        if self.broken:
            self._release()
            return
        c = self._container
        try:
            for pkt in self._stream.encode():
                c.mux(pkt)
                self._check_file()
            c.close()
            self._container = None
            self._check_file()
            self._file.close()
            self._check_file()
        except av.FFmpegError as e:
            self._release()
            self._fail(OSError(getattr(e, "errno", None) or errno.EIO, _av_message(e)))
        except BaseException:
            self._release()
            raise


class _ImageSink(FrameSink):
    """One image file (exactly one frame) or numbered images in a folder / from a %d pattern. Every file
    is written under a temporary name and renamed when complete."""

    def __init__(self, path, single: bool):
        super().__init__(path)
        self.single = single

    def _name(self, i: int) -> str:
        p = self.path
        folder, base = os.path.split(p)
        if "%" in base:
            return os.path.join(folder, base % i)
        return os.path.join(p, f"frame_{i:06d}.png")

    def write(self, image) -> None:
        a = _check_frame(image.bgr() if isinstance(image, YuvImage) else image)
        if self.single:
            if self.frames_written:
                raise ValueError(f"{self.path}: an image output holds one frame; use an .mp4, a folder of frames "
                                 "or a %06d pattern for several")
            write_image(self.path, a)
        else:
            write_image(self._name(self.frames_written), a)
        self.frames_written += 1


def _is_char_device(p: str) -> bool:
    import stat

    try:
        return stat.S_ISCHR(os.stat(p).st_mode)
    except OSError:
        return False


def output_kind(path, frames: bool = False) -> str:
    """What :func:`open_sink` writes for ``path``: "video", "image", "pattern" (numbered images from a
    ``%d`` file name) or "frames" (numbered PNGs in a folder; only with ``frames=True``). A character
    device without an extension (``/dev/null``) is a video. Raises ValueError naming the path when it has
    no known video or image extension."""
    p = os.fspath(path)
    base = os.path.basename(p.rstrip("/" + os.sep)) if frames else os.path.basename(p)
    ext = pathlib.Path(base).suffix.lower()
    if not frames and not ext and _is_char_device(p):
        return "video"  # e.g. -o /dev/null (only the poses wanted): an mp4 stream into the device
    if frames:
        if ext in VIDEO_EXTENSIONS or ext in IMAGE_EXTENSIONS:
            raise ValueError(f"{p}: a folder of frames was asked for, but the name ends in {ext!r} (give a folder "
                             "name, or drop the folder-of-frames option)")
        return "frames"
    if ext in VIDEO_EXTENSIONS:
        return "video"  # a '%' in a video's name is a plain character
    if ext in IMAGE_EXTENSIONS:
        if "%" in base:
            try:
                base % 1
            except (TypeError, ValueError):
                raise ValueError(f"{p}: bad frame-number pattern (use e.g. frame_%06d.png)") from None
            return "pattern"
        return "image"
    if not ext:
        raise ValueError(f"{p}: no video or image extension (use e.g. .mp4 or .png; for a folder of PNG frames "
                         "ask for one explicitly: --frames on the command line, frames=True in Python)")
    raise ValueError(f"{p}: unknown output type {ext!r} (use .mp4, an image extension, or a folder of frames)")


def open_sink(path, fps: float = 30.0, *, preset: str = "ultrafast", crf: int | None = None,
              max_bitrate: int | None = None, fragmented: bool = True, frames: bool = False) -> FrameSink:
    """Opens an output for frames: a video (by extension: .mp4, .mkv, .mov, .avi, ...; H.264), an image
    file (one frame), a ``name_%06d.png`` pattern (one image per frame), or — only with ``frames=True`` —
    a folder of ``frame_000000.png`` ... A path without a known extension is an error (it used to become a
    folder of PNGs silently).

    The video is created at the first frame, with that frame's size (nothing is touched before).
    ``preset``/``crf`` are libx264's (crf default 23); ``max_bitrate`` (bits/s, e.g. the input's) caps the
    rate when no ``crf`` is given. Images are written to a temporary name and renamed when complete.
    """
    p = os.fspath(path)
    kind = output_kind(p, frames)
    if kind == "video":
        return _VideoSink(p, fps, preset=preset, crf=crf, fragmented=fragmented, max_bitrate=max_bitrate)
    if kind == "image":
        return _ImageSink(p, single=True)
    if kind == "pattern":
        return _ImageSink(p, single=False)
    try:
        os.makedirs(p, exist_ok=True)
    except OSError as e:
        raise _files.WriteError(e.errno, f"{p}: cannot create the folder of frames ({e.strerror or e})") from None
    return _ImageSink(p, single=False)


# ---------------------------------------------------------------------------------------------------
# Background decoding and encoding (overlap I/O with processing)
# ---------------------------------------------------------------------------------------------------

_END = object()


def prefetch(source, depth: int = 6) -> Iterator[Frame]:
    """Iterates ``source`` with decoding ahead in a background thread (at most ``depth`` frames queued).
    Exceptions of the source are re-raised here; warnings reach the caller's warning filters. Stopping
    early (break, exception) stops the thread."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def run():
        try:
            for fr in source:
                while not stop.is_set():
                    try:
                        q.put(fr, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_END)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            q.put(("__error__", e))

    th = threading.Thread(target=run, name="tagsight-decode", daemon=True)
    th.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                break
            if isinstance(item, tuple) and len(item) == 2 and item[0] == "__error__":
                raise item[1]
            yield item
    finally:
        stop.set()
        while th.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                th.join(timeout=0.05)


class ThreadedSink(FrameSink):
    """Wraps a sink so that ``write`` only queues the frame and a background thread encodes it (at most
    ``depth`` frames queued). An encoding error is raised at the next ``write`` or at ``close`` (once);
    ``close`` always finalises the file. ``frames_written`` counts the frames queued; ``frames_accepted``
    those the wrapped sink took (after an error: the frames before it)."""

    def __init__(self, sink: FrameSink, depth: int = 6):
        import queue
        import threading

        super().__init__(sink.path)
        self.sink = sink
        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._err: BaseException | None = None
        self._raised = False
        self._th = threading.Thread(target=self._run, name="tagsight-encode", daemon=True)
        self._th.start()
        self._closed = False

    @property
    def frames_accepted(self) -> int:
        return self.sink.frames_written

    def _run(self):
        while True:
            img = self._q.get()
            if img is _END:
                return
            if self._err is not None:
                continue
            try:
                self.sink.write(img)
            except BaseException as e:  # noqa: BLE001 - handed to the producer
                self._err = e

    def _raise(self):
        self._raised = True
        raise self._err

    def write(self, image: np.ndarray) -> None:
        if self._err is not None:
            self._raise()
        if self._closed:
            raise ValueError(f"{self.path}: sink is closed")
        self._q.put(image)
        self.frames_written += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._q.put(_END)
        self._th.join()
        try:
            self.sink.close()
        finally:
            if self._err is not None and not self._raised:
                self._raise()
