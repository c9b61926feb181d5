"""Videos of evaluation episodes: captions, files that decode, and an encoder that fails
without costing the evaluation its results."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from vla_serve import eval as evaluation
from vla_serve import video

from test_eval import Policy, Task

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
pytest.importorskip("PIL")


def frames(n=12, h=60, w=90):
    """Frame i is one flat colour, different per frame."""
    return [np.full((h, w, 3), (20 * i, 255 - 20 * i, 128), np.uint8) for i in range(n)]


def test_a_caption_is_a_band_below_the_untouched_picture():
    picture = np.full((60, 200, 3), 90, np.uint8)
    short = video.caption(picture, "pick up the red cube")
    assert short.shape[1] == 200 and short.shape[0] > 60
    assert np.array_equal(short[:60], picture)
    band = short[60:]
    # White text on black: both are there.
    assert (band == 0).all(axis=2).mean() > 0.5 and (band > 200).all(axis=2).any()
    # Another instruction is another caption; a long one wraps onto more lines.
    assert not np.array_equal(video.caption(picture, "pick up the blue cube")[60:], band)
    long = video.caption(picture, " ".join(["pick up the black bowl next to the plate"] * 4))
    assert long.shape[0] > short.shape[0] and long.shape[1] == 200


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_a_short_video_decodes_with_every_frame(tmp_path, suffix):
    path = tmp_path / f"episode{suffix}"
    # Captions of different lengths: frames of different heights, padded to the largest,
    # and odd sizes, rounded up to even for H.264.
    fs = [video.caption(f, "seed 3: pick up the red cube" if i < 6 else "seed 4: a much longer instruction "
                        "that wraps onto a second line") for i, f in enumerate(frames(w=91))]
    video.write(path, fs, fps=10)
    assert path.is_file() and path.stat().st_size > 0
    assert list(tmp_path.iterdir()) == [path]  # no partial file left beside it
    if suffix == ".gif":
        from PIL import Image

        with Image.open(path) as gif:
            assert gif.n_frames == 12
            size = gif.size
            gif.seek(5)
            decoded = np.asarray(gif.convert("RGB"))
    else:
        reader = imageio_ffmpeg.read_frames(str(path))
        meta = next(reader)
        size = meta["size"]
        raw = list(reader)
        assert len(raw) == 12
        decoded = np.frombuffer(raw[5], np.uint8).reshape(size[1], size[0], 3)
    height = max(f.shape[0] for f in fs)
    assert size == ((92, height + height % 2) if suffix == ".mp4" else (91, height))
    # Frame 5's colour, within the codec's loss.
    assert np.abs(decoded[10:50, 10:80].astype(int) - (100, 155, 128)).mean() < 12


def test_unknown_suffixes_and_a_missing_directory_are_refused_before_anything_runs(tmp_path):
    with pytest.raises(video.VideoError, match=r"\.mp4, \.mov, \.mkv, \.gif"):
        video.check(tmp_path / "episode.webm")
    with pytest.raises(video.VideoError, match="no directory"):
        video.check(tmp_path / "missing" / "episode.mp4")
    # The evaluation checks before it connects: no server is needed to see the error.
    with pytest.raises(SystemExit) as e:
        evaluation.main(["--port", "1", "--video", str(tmp_path / "episode.webm")])
    assert e.value.code == 2


def test_the_encoder_starts_without_python_code_between_fork_and_exec(tmp_path, monkeypatch):
    # A preexec_fn makes Python fork the whole process, and with a gRPC channel alive
    # gRPC's fork handlers then run in the child, which can die before exec (the
    # BrokenPipeError this module exists to avoid).
    seen = {}
    real = subprocess.Popen

    def popen(*a, **kw):
        seen.update(kw)
        return real(*a, **kw)

    monkeypatch.setattr(video.subprocess, "Popen", popen)
    video.write(tmp_path / "e.mp4", frames(3), fps=10)
    assert seen.get("preexec_fn") is None and seen["start_new_session"] is True


class FilmedTask(Task):
    """The scripted task of test_eval with frames large enough to fill a pipe."""

    prompt = "pick up the red cube"

    def video_frame(self):
        return np.full((240, 320, 3), 10 * self.steps % 256, np.uint8)


def failing_encoder(tmp_path) -> str:
    """An 'ffmpeg' that reads nothing, says why on stderr and exits 1: what the crashed
    encoder looked like (its stdin closed under the frames)."""
    exe = tmp_path / "ffmpeg"
    exe.write_text(f"#!{sys.executable}\nimport sys\nsys.stderr.write('simulated encoder crash\\n')\nsys.exit(1)\n")
    exe.chmod(0o755)
    return str(exe)


def run_main(tmp_path, monkeypatch, *extra):
    monkeypatch.setattr(evaluation, "GrpcPolicy", lambda *a: ClosingPolicy())
    monkeypatch.setattr(evaluation, "make_task", lambda args: FilmedTask(succeed_at=7, max_steps=9))
    return evaluation.main(["--episodes", "3", "--quiet", "--json", str(tmp_path / "results.json"), *extra])


class ClosingPolicy(Policy):
    describe = {"model": "scripted"}
    closed = 0

    def cameras(self, task_cameras):
        return {c: c for c in task_cameras}

    def close(self):
        ClosingPolicy.closed += 1


def test_a_failing_encoder_costs_the_video_not_the_results(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(video, "ffmpeg_exe", lambda: failing_encoder(tmp_path))
    out = tmp_path / "episode.mp4"
    status = run_main(tmp_path, monkeypatch, "--video", str(out), "--video-episodes", "2")
    printed = capsys.readouterr()
    assert status == 1
    # The summary printed, the JSON written with every episode, before the video failed.
    assert "3/3 succeeded" in printed.out
    result = json.loads((tmp_path / "results.json").read_text())
    assert result["summary"]["successes"] == 3 and len(result["episodes"]) == 3
    # One line that says what failed, with the encoder's own words, and no traceback.
    assert "error: --video" in printed.err and "simulated encoder crash" in printed.err
    assert "exited with status 1" in printed.err and "Traceback" not in printed.err
    assert "results are complete" in printed.err
    # Nothing at the video's path, no partial file.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ffmpeg", "results.json"]


def test_the_evaluation_writes_its_captioned_video(tmp_path, monkeypatch, capsys):
    ClosingPolicy.closed = 0
    out = tmp_path / "episode.mp4"
    assert run_main(tmp_path, monkeypatch, "--video", str(out), "--video-episodes", "2") == 0
    assert ClosingPolicy.closed == 1
    # Two episodes of 7 steps, each with its first frame: 16 frames, captioned.
    assert f"wrote {out} (16 frames)" in capsys.readouterr().out
    reader = imageio_ffmpeg.read_frames(str(out))
    width, height = next(reader)["size"]
    assert width == 320 and height > 240
    assert sum(1 for _ in reader) == 16
