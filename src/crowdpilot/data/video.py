"""H.264 MP4 encoding and decoding of RGB frames with PyAV (libx264), for the store and for videos."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np


class Mp4Writer:
    """H.264 MP4 of RGB uint8 frames at ``fps``; the first frame fixes the size. A context manager.

    ``pix_fmt="yuv444p"`` keeps full colour resolution (the store's choice, for small images);
    ``"yuv420p"`` plays everywhere (videos for people). ``crf`` 0 is lossless (the decoded YUV equals
    the encoded), 23 is x264's default.
    """

    def __init__(self, path: str | Path, fps: int = 10, crf: int = 20, pix_fmt: str = "yuv420p"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self.path), mode="w")
        self._fps, self._crf, self._pix_fmt = fps, crf, pix_fmt
        self._stream = None
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        if self._stream is None:
            self._stream = self._container.add_stream("libx264", rate=self._fps)
            self._stream.width, self._stream.height = frame.shape[1], frame.shape[0]
            self._stream.pix_fmt = self._pix_fmt
            self._stream.options = {"crf": str(self._crf)}
        video = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        video.pts = self.frames
        for packet in self._stream.encode(video):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is None:
            return
        if self._stream is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        self._container = None

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_mp4(path: str | Path) -> np.ndarray:
    """All frames of an MP4 as (N, H, W, 3) uint8 RGB."""
    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)
