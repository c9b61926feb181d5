"""Videos of evaluation episodes: every frame captioned with its episode's instruction,
encoded once the run is over from the frames it kept.

MP4, MOV and MKV are H.264 through ffmpeg (imageio-ffmpeg's binary, else one on PATH);
GIF is Pillow's. The file appears whole or not at all: the encoder writes a partial file
beside it and only a finished encode is renamed into place.

ffmpeg is started without any Python code between fork and exec (no ``preexec_fn``), so
Python spawns it with vfork. imageio-ffmpeg's own writer starts it with
``preexec_fn=os.setpgrp``, which makes Python fork the whole process: with the
evaluation's gRPC channel alive, gRPC's fork handlers then run in the child, which can
die before it execs ffmpeg (gRPC logs ``epoll_wait error: Bad file descriptor``) and the
first frame written fails with ``BrokenPipeError``.
"""

from __future__ import annotations

import functools
import os
import pathlib
import shutil
import subprocess
import tempfile
from typing import Iterable, Iterator, Sequence

import numpy as np

#: What ``write`` encodes, by the path's suffix.
SUFFIXES = (".mp4", ".mov", ".mkv", ".gif")

CAPTION_FG = (255, 255, 255)
CAPTION_BG = (0, 0, 0)


class VideoError(RuntimeError):
    """The video could not be written (nothing is left at its path)."""


def ffmpeg_exe() -> str:
    """imageio-ffmpeg's ffmpeg (it honours ``IMAGEIO_FFMPEG_EXE``), else ``ffmpeg`` on PATH."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        pass
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise VideoError("an MP4 needs ffmpeg: pip install imageio-ffmpeg (the client's [sim] extra), "
                         "or put ffmpeg on PATH")
    return exe


def check(path: pathlib.Path) -> None:
    """Raises VideoError unless ``write`` can encode to ``path``: a known suffix, Pillow
    (captions, GIF), ffmpeg for the others, and a directory to write in. Called before a
    run, so that a run is not spent on a video that cannot be written."""
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise VideoError(f"{path}: the video's name must end in {', '.join(SUFFIXES)}")
    try:
        import PIL  # noqa: F401
    except ImportError:
        raise VideoError("videos need Pillow: pip install pillow (the client's [sim] extra)") from None
    if suffix != ".gif":
        ffmpeg_exe()
    parent = path.parent if str(path.parent) else pathlib.Path(".")
    if not parent.is_dir():
        raise VideoError(f"{path}: no directory {parent}")


@functools.lru_cache(maxsize=8)
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow before 10.1: one bitmap size
        return ImageFont.load_default()


def _wrap(draw, text: str, font, width: int) -> list[str]:
    """``text`` in lines that fit ``width`` pixels, broken between words (a word longer
    than the width gets a line of its own)."""
    lines: list[str] = []
    line = ""
    for word in text.split():
        candidate = f"{line} {word}" if line else word
        if line and draw.textlength(candidate, font=font) > width:
            lines.append(line)
            line = word
        else:
            line = candidate
    if line or not lines:
        lines.append(line)
    return lines


def caption(frame: np.ndarray, text: str) -> np.ndarray:
    """``frame`` (H x W x 3 uint8) above a black band with ``text`` in white, wrapped to
    the frame's width: the band grows with the text, the picture is untouched."""
    from PIL import Image, ImageDraw

    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    h, w = frame.shape[:2]
    # About 28 characters across at most, readable at the 224-480 px the tasks record.
    font = _font(max(11, min(18, w // 28)))
    pad = 4
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    lines = _wrap(probe, text, font, w - 2 * pad)
    top, bottom = font.getbbox("Ag")[1], font.getbbox("Ag")[3]
    line_h = bottom + max(2, (bottom - top) // 4)
    band = len(lines) * line_h + 2 * pad
    image = Image.new("RGB", (w, h + band), CAPTION_BG)
    image.paste(Image.fromarray(frame), (0, 0))
    draw = ImageDraw.Draw(image)
    for i, line in enumerate(lines):
        draw.text((pad, h + pad + i * line_h), line, fill=CAPTION_FG, font=font)
    return np.asarray(image)


def _canvas(frames: Sequence[np.ndarray], even: bool) -> tuple[int, int]:
    """The height and width every frame is padded to: the largest of each (captions of
    different lengths differ in height), rounded up to even for H.264's 4:2:0 chroma."""
    if not frames:
        raise VideoError("no frames to write")
    for f in frames:
        if f.ndim != 3 or f.shape[2] != 3:
            raise VideoError(f"frames must be H x W x 3, got {f.shape}")
    h = max(f.shape[0] for f in frames)
    w = max(f.shape[1] for f in frames)
    if even:
        h, w = h + h % 2, w + w % 2
    return h, w


def _padded(frames: Iterable[np.ndarray], h: int, w: int) -> Iterator[np.ndarray]:
    for f in frames:
        f = np.asarray(f, dtype=np.uint8)
        if f.shape[:2] != (h, w):
            out = np.zeros((h, w, 3), np.uint8)
            out[: f.shape[0], : f.shape[1]] = f
            f = out
        yield np.ascontiguousarray(f)


def _partial(path: pathlib.Path) -> pathlib.Path:
    # The same suffix, so that ffmpeg picks the container from it.
    return path.with_name(f".{path.stem}.partial{path.suffix}")


def write(path: pathlib.Path, frames: Sequence[np.ndarray], fps: float) -> None:
    """Encodes ``frames`` (H x W x 3 uint8, sizes may differ: each is padded with black to
    the largest) to ``path`` at ``fps``; raises VideoError saying why it could not, with
    nothing left at ``path``."""
    path = pathlib.Path(path)
    check(path)
    if fps <= 0:
        raise VideoError(f"fps must be positive, got {fps}")
    gif = path.suffix.lower() == ".gif"
    h, w = _canvas(frames, even=not gif)
    partial = _partial(path)
    try:
        if gif:
            _write_gif(partial, _padded(frames, h, w), fps)
        else:
            _write_ffmpeg(partial, _padded(frames, h, w), len(frames), h, w, fps)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def _write_gif(path: pathlib.Path, frames: Iterator[np.ndarray], fps: float) -> None:
    from PIL import Image

    images = (Image.fromarray(f) for f in frames)
    first = next(images)
    try:
        first.save(path, format="GIF", save_all=True, append_images=images,
                   duration=round(1000 / fps), loop=0)
    except (OSError, ValueError) as e:
        raise VideoError(f"writing the GIF failed: {e}") from e


def _write_ffmpeg(path: pathlib.Path, frames: Iterator[np.ndarray], n: int, h: int, w: int, fps: float) -> None:
    exe = ffmpeg_exe()
    cmd = [exe, "-hide_banner", "-loglevel", "error", "-y",
           "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-framerate", f"{fps:g}", "-i", "pipe:0",
           "-an", "-c:v", "libx264", "-pix_fmt", "yuv420p", str(path)]
    # ffmpeg's messages go to a file, not a pipe: an unread pipe that fills up would
    # stall ffmpeg, and with it the frames written to its stdin.
    with tempfile.TemporaryFile() as log:
        try:
            # Its own session: a Ctrl-C in the terminal reaches the evaluation, which
            # then stops ffmpeg itself (below), rather than killing the encode under it.
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log,
                                    start_new_session=True)
        except OSError as e:
            raise VideoError(f"could not start ffmpeg ({exe}): {e}") from e
        written, broken = 0, None
        try:
            try:
                for f in frames:
                    proc.stdin.write(f.data)
                    written += 1
            except OSError as e:  # BrokenPipeError: ffmpeg has exited
                broken = e
            try:
                proc.stdin.close()
            except OSError as e:
                broken = broken or e
            # Encoding takes well under 0.1 s a frame at these sizes; past that it hangs.
            limit = 60 + 0.2 * n
            try:
                status = proc.wait(timeout=limit)
            except subprocess.TimeoutExpired:
                raise VideoError(f"ffmpeg ({exe}) had not finished {n} frames after {limit:.0f} s") from None
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if status != 0 or broken is not None:
            log.seek(0)
            said = log.read().decode(errors="replace").strip()
            tail = said[-1500:] if said else "(nothing on its stderr)"
            raise VideoError(f"ffmpeg ({exe}) exited with status {status} after {written} of {n} frames"
                             f"{f' ({broken})' if broken else ''}: {tail}")
