"""Frame sources and sinks: video files (PyAV), single images and folders of images (Pillow).

Frames are HxWx3 ``uint8`` BGR arrays (OpenCV's order, what :func:`tagsight.detect` takes).

* :func:`open_source` opens a video file, an image, or a folder of images (sorted by name) and returns a
  :class:`FrameSource`: iterate it for :class:`Frame` objects (``index``, ``time`` in seconds,
  ``image``). A truncated or corrupt video yields the frames that decode, then warns once and stops.
* :func:`open_sink` opens an output: an H.264 mp4 (libx264, yuv420p; yuv444p when the size is odd, since
  4:2:0 needs even sizes), an image file (one frame), or a folder / ``%d`` pattern of numbered images.
  Use it as a context manager: the file is finalised even when the run is interrupted. The mp4 is
  written *fragmented* (a fragment per key frame, a key frame every 2 s), so even a killed run leaves a
  file that plays up to the last fragment.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
import warnings
from typing import Iterator

import numpy as np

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
    image: np.ndarray
    """HxWx3 uint8 BGR."""


def read_image(path) -> np.ndarray:
    """Reads an image file as HxWx3 uint8 BGR. Raises ValueError naming the file when it cannot."""
    from PIL import Image, UnidentifiedImageError

    path = os.fspath(path)
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode not in ("RGB", "L"):
                im = im.convert("RGBA").convert("RGB") if "A" in im.mode or im.mode == "P" else im.convert("RGB")
            if im.mode == "L":
                im = im.convert("RGB")
            a = np.asarray(im, dtype=np.uint8)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not an image") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise ValueError(f"{path}: cannot read image ({e.__class__.__name__}: {e})") from None
    return np.ascontiguousarray(a[:, :, ::-1])


def write_image(path, image: np.ndarray) -> None:
    """Writes an HxW gray or HxWx3 BGR uint8 image; the format follows the extension."""
    from PIL import Image

    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3)):
        raise ValueError(f"write_image needs HxW or HxWx3 uint8, got {a.dtype} {a.shape}")
    if a.ndim == 3 and a.shape[2] == 3:
        a = a[:, :, ::-1]
    elif a.ndim == 3:
        a = a[:, :, 0]
    path = pathlib.Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        Image.fromarray(np.ascontiguousarray(a)).save(path)
    except (ValueError, KeyError) as e:
        raise ValueError(f"{path}: cannot write image ({e})") from None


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

    def __iter__(self) -> Iterator[Frame]:  # pragma: no cover - overridden
        raise NotImplementedError

    def __repr__(self):
        return (f"<{type(self).__name__} {self.kind} {self.path!r} {self.width}x{self.height} "
                f"@{self.fps:g} fps, {self.frame_count} frames>")


class _VideoSource(FrameSource):
    kind = "video"

    def __init__(self, path, threads: bool = True):
        import av

        p = os.fspath(path)
        if not os.path.exists(p):
            raise FileNotFoundError(f"{p}: no such file")
        if os.path.isdir(p):
            raise ValueError(f"{p}: is a folder, not a video")
        try:
            self._container = av.open(p)
        except av.FFmpegError as e:
            raise ValueError(f"{p}: cannot read video ({_av_message(e)})") from None
        if not self._container.streams.video:
            self._container.close()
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
            self._container.close()
            raise ValueError(f"{p}: video stream has no frame size (corrupt header?)")
        super().__init__(p, cc.width, cc.height, fps, count)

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


def _av_message(e: Exception) -> str:
    s = getattr(e, "strerror", None) or str(e)
    s = str(s).strip().splitlines()[0] if str(s).strip() else e.__class__.__name__
    return s


class _ImageListSource(FrameSource):
    def __init__(self, path, files: list[pathlib.Path], fps: float, kind: str):
        self.kind = kind
        self._files = files
        first = read_image(files[0])
        self._first = first
        super().__init__(path, first.shape[1], first.shape[0], fps, len(files))

    def __iter__(self) -> Iterator[Frame]:
        for i, f in enumerate(self._files):
            if i == 0 and self._first is not None:
                img = self._first
            else:
                img = read_image(f)
            if img.shape[:2] != (self.height, self.width):
                raise ValueError(f"{f}: size {img.shape[1]}x{img.shape[0]} differs from the first frame's "
                                 f"{self.width}x{self.height}")
            self.frames_read = i + 1
            yield Frame(i, i / self.fps, img)


def open_source(path, fps: float | None = None, threads: bool = True) -> FrameSource:
    """Opens a video file, an image file or a folder of images (sorted by file name) as frames.

    ``fps`` sets the frame rate of image inputs (default 30; a video's own rate is kept).
    Raises FileNotFoundError / ValueError with the path when the input cannot be read.
    """
    p = pathlib.Path(os.fspath(path))
    if fps is not None and not (fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise ValueError(f"{p}: folder holds no images ({', '.join(sorted(IMAGE_EXTENSIONS))})")
        return _ImageListSource(p, files, fps or 30.0, "folder")
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    if p.suffix.lower() in IMAGE_EXTENSIONS:
        return _ImageListSource(p, [p], fps or 30.0, "image")
    return _VideoSource(p, threads=threads)


class FrameSink(_Closeable):
    """Where output frames go. ``write(image)``, ``close()``; a context manager. ``frames_written``."""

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


class _VideoSink(FrameSink):
    def __init__(self, path, fps: float, preset: str = "ultrafast", crf: int = 23, codec: str = "libx264",
                 threads: int = 0, fragmented: bool = True):
        super().__init__(path)
        if not (fps > 0 and np.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps = fps
        self.preset = preset
        self.crf = crf
        self.codec = codec
        self.threads = threads
        self.fragmented = fragmented
        self._container = None
        self._stream = None
        self._size = None
        self._pix_fmt = None
        parent = pathlib.Path(self.path).parent
        if not parent.exists():
            parent.mkdir(parents=True, exist_ok=True)

    def _open(self, w: int, h: int) -> None:
        import av
        from fractions import Fraction

        opts = {}
        if pathlib.Path(self.path).suffix.lower() in (".mp4", ".m4v", ".mov"):
            opts["movflags"] = "frag_keyframe+empty_moov+default_base_moof" if self.fragmented else "+faststart"
        if self.fragmented:
            # Hand every fragment to the OS as soon as it is complete (not when the I/O buffer fills).
            opts["flush_packets"] = "1"
        try:
            self._container = av.open(self.path, "w", options=opts)
        except (av.FFmpegError, OSError) as e:
            raise OSError(f"{self.path}: cannot create video ({_av_message(e)})") from None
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
            st.options = {"preset": self.preset, "crf": str(self.crf)}
        st.codec_context.gop_size = max(1, int(round(2 * self.fps)))
        # Say what the pixels are (BT.601, limited range), so players do not guess BT.709 for HD sizes.
        for attr, val in (("colorspace", 6), ("color_range", 1), ("color_primaries", 6), ("color_trc", 6)):
            try:
                setattr(st.codec_context, attr, val)
            except (AttributeError, TypeError, ValueError):
                pass
        st.thread_type = "AUTO"
        if self.threads:
            st.thread_count = self.threads
        self._stream = st
        self._size = (w, h)

    def write(self, image: np.ndarray) -> None:
        import av

        a = _check_frame(image, self._size)
        if self._container is None:
            self._open(a.shape[1], a.shape[0])
        # Zero-copy view of the frame, converted by swscale (BT.601, what the metadata below says).
        vf = av.VideoFrame.from_numpy_buffer(np.ascontiguousarray(a), format="bgr24").reformat(format=self._pix_fmt)
        vf.pts = self.frames_written
        vf.time_base = self._tb
        for pkt in self._stream.encode(vf):
            self._container.mux(pkt)
        self.frames_written += 1

    def close(self) -> None:
        if self._container is None:
            return
        c, self._container = self._container, None
        try:
            for pkt in self._stream.encode():
                c.mux(pkt)
        finally:
            c.close()


class _ImageSink(FrameSink):
    """One image file (exactly one frame) or numbered images in a folder / from a %d pattern."""

    def __init__(self, path, single: bool):
        super().__init__(path)
        self.single = single

    def _name(self, i: int) -> str:
        p = self.path
        if "%" in os.path.basename(p):
            return p % i
        return os.path.join(p, f"frame_{i:06d}.png")

    def write(self, image: np.ndarray) -> None:
        a = _check_frame(image)
        if self.single:
            if self.frames_written:
                raise ValueError(f"{self.path}: an image output holds one frame; use an .mp4, a folder or a "
                                 "%06d pattern for several")
            write_image(self.path, a)
        else:
            name = self._name(self.frames_written)
            write_image(name, a)
        self.frames_written += 1


def open_sink(path, fps: float = 30.0, *, preset: str = "ultrafast", crf: int = 23,
              fragmented: bool = True) -> FrameSink:
    """Opens an output for frames: a video (by extension: .mp4, .mkv, .mov, .avi, ...; H.264), an image
    file (one frame), or a folder / ``name_%06d.png`` pattern (one PNG per frame).

    The video is created at the first frame, with that frame's size. ``preset``/``crf`` are libx264's.
    """
    p = os.fspath(path)
    ext = pathlib.Path(p).suffix.lower()
    if "%" in os.path.basename(p):
        try:
            os.path.basename(p) % 1
        except (TypeError, ValueError):
            raise ValueError(f"{p}: bad frame-number pattern (use e.g. frame_%06d.png)") from None
        if ext not in IMAGE_EXTENSIONS:
            raise ValueError(f"{p}: a frame pattern needs an image extension ({', '.join(sorted(IMAGE_EXTENSIONS))})")
        pathlib.Path(p).parent.mkdir(parents=True, exist_ok=True)
        return _ImageSink(p, single=False)
    if ext in VIDEO_EXTENSIONS:
        return _VideoSink(p, fps, preset=preset, crf=crf, fragmented=fragmented)
    if ext in IMAGE_EXTENSIONS:
        return _ImageSink(p, single=True)
    if os.path.isdir(p) or p.endswith(os.sep) or not ext:
        os.makedirs(p, exist_ok=True)
        return _ImageSink(p, single=False)
    raise ValueError(f"{p}: unknown output type {ext!r} (use .mp4, an image extension or a folder)")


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
    ``depth`` frames queued). An encoding error is raised at the next ``write`` or at ``close``; ``close``
    always finalises the file."""

    def __init__(self, sink: FrameSink, depth: int = 6):
        import queue
        import threading

        super().__init__(sink.path)
        self.sink = sink
        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._err: BaseException | None = None
        self._th = threading.Thread(target=self._run, name="tagsight-encode", daemon=True)
        self._th.start()
        self._closed = False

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

    def write(self, image: np.ndarray) -> None:
        if self._err is not None:
            raise self._err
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
            if self._err is not None:
                raise self._err
