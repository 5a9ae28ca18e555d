"""Camera images as video: encoding one episode, decoding a time range, PNG frames, and the shared mp4 of a
camera that episode videos are appended to by copying their packets."""

from __future__ import annotations

import io
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from mapvla.data.lerobot.errors import DatasetError
from mapvla.data.lerobot.paths import DEFAULT_FPS, VIDEO_PATH

__all__ = [
    "VideoConfig",
    "DEFAULT_VIDEO",
    "encode_video",
    "decode_video",
    "iter_frames",
    "iter_timed_frames",
    "decode_png",
    "psnr",
    "VideoSink",
]


@dataclass(frozen=True)
class VideoConfig:
    """How camera images are encoded. The defaults keep compression loss small (about 39 dB PSNR on 128x128
    LIBERO renders, near the ~40 dB that yuv420p chroma subsampling alone allows) at ~1-3 KB per frame."""

    codec: str = "libx264"
    crf: int = 10
    pix_fmt: str = "yuv420p"
    preset: str = "medium"
    gop: int = 40  # a key frame every 2 s at 20 fps (random access for frame-level loaders)
    threads: int = 1  # encoder threads (one per worker process is fastest overall on few cores)

    def options(self) -> dict[str, str]:
        # bf=0: no B-frames, so that packets can be copied between files with shifted timestamps
        opts = {"crf": str(self.crf), "g": str(self.gop), "bf": "0", "threads": str(self.threads)}
        if self.preset:
            opts["preset"] = self.preset
        return opts


#: The default encoding (a module constant, so that signatures can name it without calling anything).
DEFAULT_VIDEO = VideoConfig()


def encode_video(
    frames: np.ndarray, path: str | os.PathLike, fps: int = DEFAULT_FPS, config: VideoConfig = DEFAULT_VIDEO
) -> None:
    """Encode ``(T, H, W, 3)`` uint8 RGB frames into an mp4 whose frame ``k`` is shown at ``k / fps`` seconds.

    No B-frames, so presentation and decoding order agree and per-episode files can be concatenated by copying
    packets with shifted timestamps.
    """
    import av

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise DatasetError(f"{path}: frames must be non-empty (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    t, h, w, _ = frames.shape
    if config.pix_fmt in ("yuv420p", "yuvj420p") and (h % 2 or w % 2):
        raise DatasetError(f"{path}: {config.pix_fmt} needs even image sides, got {h}x{w}")
    tb = Fraction(1, int(fps))
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream(config.codec, rate=int(fps), options=config.options())
        stream.width, stream.height, stream.pix_fmt = w, h, config.pix_fmt
        for i in range(t):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frames[i]), format="rgb24")
            vf.pts, vf.time_base = i, tb
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():  # flush the encoder's delayed frames
            container.mux(packet)


def decode_video(
    path: str | os.PathLike,
    start_s: float = 0.0,
    end_s: float | None = None,
    fps: float = DEFAULT_FPS,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Frames whose timestamps lie in ``[start_s, end_s)`` (to half a frame) as ``(T, H, W, 3)`` uint8 RGB,
    optionally scaled by the decoder to ``size = (height, width)``."""
    frames = list(iter_frames(path, start_s, end_s, fps, size))
    if not frames:
        raise DatasetError(f"{path}: no frames between t={start_s}s and t={end_s}s")
    return np.stack(frames)


def iter_frames(path, start_s: float, end_s: float | None, fps: float, size=None) -> Iterator[np.ndarray]:
    """The frames of :func:`iter_timed_frames`, without their times."""
    for _, img in iter_timed_frames(path, start_s, end_s, fps, size):
        yield img


def iter_timed_frames(
    path, start_s: float, end_s: float | None, fps: float, size=None
) -> Iterator[tuple[float, np.ndarray]]:
    """``(time in s, (H, W, 3) uint8)`` of each frame shown in ``[start_s, end_s)``, to half a frame."""
    import av

    half = 0.5 / fps
    kw = {"format": "rgb24"}
    if size is not None:
        kw.update(height=int(size[0]), width=int(size[1]), interpolation="AREA")
    try:
        container = av.open(str(path))
    except (OSError, av.error.FFmpegError) as e:
        raise DatasetError(f"{path}: cannot open video: {e}") from e
    with container:
        if not container.streams.video:
            raise DatasetError(f"{path}: no video stream")
        stream = container.streams.video[0]
        if start_s > half:
            # to the key frame at or before the start: decoding must begin on one
            container.seek(
                max(0, int((start_s - half) / stream.time_base)),
                stream=stream,
                backward=True,
                any_frame=False,
            )
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * stream.time_base)
            if t < start_s - half:
                continue
            if end_s is not None and t >= end_s - half:
                break
            yield t, frame.to_ndarray(**kw)


def size_tuple(size) -> tuple[int, int] | None:
    """``None``, an int side or ``(height, width)`` as ``(height, width)`` or ``None``."""
    if size is None:
        return None
    if isinstance(size, int):
        return (size, size)
    return (int(size[0]), int(size[1]))


def decode_png(value, size: tuple[int, int] | None = None) -> np.ndarray:
    """One image cell of a LeRobot ``image`` column (``{"bytes": ..., "path": ...}`` or bytes) as
    ``(H, W, 3)`` uint8, optionally box-scaled to ``size = (height, width)``."""
    from PIL import Image

    data = value.get("bytes") if isinstance(value, dict) else value
    img = Image.open(io.BytesIO(data)).convert("RGB")
    if size is not None:
        img = img.resize((size[1], size[0]), Image.Resampling.BOX)
    return np.asarray(img, dtype=np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB between two uint8 image arrays (``inf`` when identical)."""
    if a.shape != b.shape:
        raise ValueError(f"psnr: shapes differ {a.shape} vs {b.shape}")
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


class VideoSink:
    """The shared mp4 of one camera: episode videos are appended by copying their packets, time-shifted.

    A new file is started when the stream's codec parameters change or the current file has grown past
    ``max_mb`` (``file-001`` ..., a new ``chunk-XXX`` folder every ``chunks_size`` files).
    """

    def __init__(self, root: Path, key: str, fps: int, max_mb: float, chunks_size: int):
        self.root, self.key, self.fps = root, key, fps
        self.max_bytes = max_mb * 2**20
        self.chunks_size = chunks_size
        self.chunk, self.file = 0, -1
        self.container = self.stream = None
        self.frames = 0
        self.bytes = 0
        self._signature = None
        self.info: dict | None = None

    def _open_next(self, template) -> None:
        import av

        self.close()
        self.file += 1
        if self.file >= self.chunks_size:
            self.chunk, self.file = self.chunk + 1, 0
        path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w", format="mp4")
        self.stream = self.container.add_stream_from_template(template)
        self.frames, self.bytes = 0, 0

    def append(self, src: Path, n_frames: int, where: str) -> dict:
        """Copy the episode video ``src`` (``n_frames`` frames) to the end of the camera's file; returns the
        episode's ``videos/<key>/...`` columns (file indices and time range)."""
        import av

        with av.open(str(src)) as c:
            s = c.streams.video[0]
            cc = s.codec_context
            sig = (cc.name, s.width, s.height, s.pix_fmt, bytes(cc.extradata or b""))
            if self.container is None or sig != self._signature or self.bytes > self.max_bytes:
                self._open_next(s)
                self._signature = sig
            if self.info is None:
                self.info = {
                    "video.height": s.height,
                    "video.width": s.width,
                    "video.codec": cc.name,
                    "video.pix_fmt": s.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": int(self.fps),
                    "video.channels": 3,
                    "has_audio": False,
                }
            from_s = self.frames / self.fps
            offset = from_s / s.time_base
            if abs(offset - round(offset)) > 1e-6:
                raise DatasetError(f"{where}: {src} time base {s.time_base} cannot express t={from_s}")
            offset = round(offset)
            n = 0
            for packet in c.demux(s):
                if packet.dts is None:  # the demuxer's empty flush packet
                    continue
                packet.pts += offset
                packet.dts += offset
                packet.stream = self.stream
                self.container.mux(packet)
                self.bytes += packet.size
                n += 1
        if n != n_frames:
            raise DatasetError(f"{where}: video {src} has {n} frames but the episode has {n_frames}")
        self.frames += n
        return {
            f"videos/{self.key}/chunk_index": self.chunk,
            f"videos/{self.key}/file_index": self.file,
            f"videos/{self.key}/from_timestamp": from_s,
            f"videos/{self.key}/to_timestamp": self.frames / self.fps,
        }

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container = self.stream = None
