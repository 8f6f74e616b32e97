"""MP4 files of episode frames (`storm eval --record N`), written with the ffmpeg that the
`imageio-ffmpeg` wheel ships, so no system ffmpeg is needed.

H.264 in yuv420p, the format every browser and LeRobot's eval videos use. The file is written under
a temporary name in the same folder and renamed when ffmpeg has finished, so a reader never sees a
half-written video.
"""

import os

import numpy as np


def write_mp4(path, frames, count, height, width, fps):
    """`frames`: `count` upright RGB images of `height` x `width`, concatenated row-major (bytes)."""
    import imageio_ffmpeg  # imported here: only recording needs it

    data = np.frombuffer(frames, dtype=np.uint8)
    if data.size != count * height * width * 3:
        raise ValueError(
            f"{path}: {data.size} bytes for {count} frames of {height}x{width}x3"
        )
    data = data.reshape(count, height, width, 3)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp-{os.getpid()}.mp4")
    try:
        # macro_block_size 2: yuv420p needs even sizes, and 16 (the default) would rescale
        # frames whose side is not a multiple of 16.
        writer = imageio_ffmpeg.write_frames(
            tmp,
            (width, height),
            fps=fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            macro_block_size=2,
            ffmpeg_log_level="error",
        )
        writer.send(None)  # start the generator
        for frame in data:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
