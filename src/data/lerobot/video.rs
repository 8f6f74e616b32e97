//! LeRobot's MP4 videos, decoded and encoded by an FFmpeg binary driven through raw rgb24 pipes.
//!
//! The binary is `$STORM_FFMPEG`, else `ffmpeg` on `PATH` (Debian's package: libdav1d, libsvtav1,
//! libx264), else the static build that the simulators' venv already ships in its pinned
//! `imageio-ffmpeg` wheel (`$STORM_VENV` or `./.venv`; it has the same codecs). A subprocess rather
//! than a binding to libav*: nothing to compile, and the wheel's binary is there wherever storm's
//! tests run.
//!
//! Frames are picked as lerobot's `decode_video_frames` picks them: every decoded frame's
//! presentation time is `pts · time_base` (read from FFmpeg's `showinfo` filter, in the stream's own
//! time base, `-copyts` so nothing is shifted), each query time takes the nearest frame, distances
//! in f32 as torch computes them, and a query with no frame nearer than the tolerance is refused.
//! Colour conversion to RGB uses swscale's bilinear filter, as PyAV's `to_rgb()` does.

use std::io::{BufRead, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use super::LerobotError;

/// LeRobotDataset's default `tolerance_s`: a query must land within this of a frame.
pub const TOLERANCE_S: f64 = 1e-4;

/// An FFmpeg binary.
#[derive(Debug, Clone)]
pub struct Ffmpeg {
    pub path: PathBuf,
}

fn ffmpeg_err(path: &Path, message: String) -> LerobotError {
    LerobotError::Ffmpeg {
        path: path.into(),
        message,
    }
}

impl Ffmpeg {
    /// Find the binary as the module doc says, looking in `venv` (the simulators' venv, when the
    /// caller knows it) before `$STORM_VENV` and `./.venv`; the error names every place looked at.
    pub fn locate(venv: Option<&Path>) -> Result<Self, LerobotError> {
        let mut tried = Vec::new();
        if let Some(p) = std::env::var_os("STORM_FFMPEG") {
            return Ok(Self { path: p.into() });
        }
        tried.push("$STORM_FFMPEG".to_string());
        if let Some(paths) = std::env::var_os("PATH") {
            for dir in std::env::split_paths(&paths) {
                let p = dir.join("ffmpeg");
                if p.is_file() {
                    return Ok(Self { path: p });
                }
            }
        }
        tried.push("ffmpeg on PATH".into());
        let mut venvs: Vec<PathBuf> = venv.map(Path::to_path_buf).into_iter().collect();
        venvs.extend(std::env::var_os("STORM_VENV").map(PathBuf::from));
        venvs.push(PathBuf::from(".venv"));
        venvs.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv"));
        for v in venvs {
            let Ok(libs) = std::fs::read_dir(v.join("lib")) else {
                tried.push(format!(
                    "{}/lib/python*/site-packages/imageio_ffmpeg",
                    v.display()
                ));
                continue;
            };
            for lib in libs.flatten() {
                let bins = lib.path().join("site-packages/imageio_ffmpeg/binaries");
                tried.push(bins.display().to_string());
                if let Ok(files) = std::fs::read_dir(&bins) {
                    for f in files.flatten() {
                        let name = f.file_name().to_string_lossy().into_owned();
                        if name.starts_with("ffmpeg-") {
                            return Ok(Self { path: f.path() });
                        }
                    }
                }
            }
        }
        Err(LerobotError::NoFfmpeg { tried })
    }

    fn command(&self) -> Command {
        let mut c = Command::new(&self.path);
        c.arg("-nostdin").arg("-hide_banner");
        c
    }
}

/// Decoded frames of one stretch of a video: RGB `(H, W, 3)` each, with their times in seconds.
pub struct Decoded {
    pub height: usize,
    pub width: usize,
    pub frames: Vec<Vec<u8>>,
    pub times: Vec<f64>,
}

/// Decode `path`'s first video stream (`height`×`width`, as `meta/info.json` says) from a little
/// before `start` until the first frame at or after `end` (seconds, the file's own timestamps).
pub fn decode(
    ffmpeg: &Ffmpeg,
    path: &Path,
    (height, width): (usize, usize),
    start: f64,
    end: f64,
) -> Result<Decoded, LerobotError> {
    // Input seeking lands on the keyframe before the position; a second of margin keeps every
    // frame that could be nearest to `start`.
    let seek = (start - 1.0).max(0.0);
    let mut child = ffmpeg
        .command()
        .args(["-loglevel", "info", "-copyts", "-ss"])
        .arg(format!("{seek}"))
        .arg("-i")
        .arg(path)
        .args([
            "-map",
            "0:v:0",
            "-vf",
            "showinfo",
            "-sws_flags",
            "bilinear",
            "-fps_mode",
            "passthrough",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "pipe:1",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| ffmpeg_err(path, format!("cannot run {}: {e}", ffmpeg.path.display())))?;
    let stderr = child.stderr.take().expect("piped");
    type Line = Result<(i64, (i64, i64), String), String>;
    let (tx, rx) = std::sync::mpsc::channel::<Line>();
    // showinfo logs each frame before it reaches the output, so the main thread can wait for
    // frame k's line after reading frame k's pixels.
    let log = std::thread::spawn(move || {
        let mut tb = None;
        let mut rest = Vec::new();
        for line in std::io::BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if let Some(t) = line.split("config in time_base: ").nth(1) {
                let t = t.split(',').next().unwrap_or("");
                tb = t
                    .split_once('/')
                    .and_then(|(n, d)| Some((n.trim().parse().ok()?, d.trim().parse().ok()?)));
            } else if line.contains("Parsed_showinfo") && line.contains(" pts:") {
                let pts = line
                    .split(" pts:")
                    .nth(1)
                    .and_then(|s| s.split_whitespace().next())
                    .and_then(|s| s.parse::<i64>().ok());
                let size = line
                    .split(" s:")
                    .nth(1)
                    .and_then(|s| s.split_whitespace().next())
                    .unwrap_or("")
                    .to_string();
                match (pts, tb) {
                    (Some(p), Some(tb)) => {
                        let _ = tx.send(Ok((p, tb, size)));
                    }
                    _ => {
                        let _ = tx.send(Err(format!("unreadable showinfo line `{line}`")));
                    }
                }
            } else if rest.len() < 20 {
                rest.push(line);
            }
        }
        rest
    });
    let mut stdout = child.stdout.take().expect("piped");
    let n = height * width * 3;
    let mut out = Decoded {
        height,
        width,
        frames: Vec::new(),
        times: Vec::new(),
    };
    let mut done_early = false;
    loop {
        let mut buf = vec![0u8; n];
        match read_full(&mut stdout, &mut buf) {
            Ok(true) => {}
            Ok(false) => break,
            Err(e) => return Err(ffmpeg_err(path, format!("reading frames: {e}"))),
        }
        let (pts, (num, den), size) = match rx.recv() {
            Ok(Ok(v)) => v,
            Ok(Err(m)) => {
                let _ = child.kill();
                return Err(ffmpeg_err(path, m));
            }
            Err(_) => {
                let _ = child.kill();
                return Err(ffmpeg_err(path, "a frame without its showinfo line".into()));
            }
        };
        if size != format!("{width}x{height}") {
            let _ = child.kill();
            let _ = child.wait();
            return Err(LerobotError::Shape {
                path: path.into(),
                feature: "video frames".into(),
                declared: vec![height, width, 3],
                found: format!("frames of {size} (width x height)"),
            });
        }
        // As PyAV: `frame.pts * float(stream.time_base)`.
        let t = pts as f64 * (num as f64 / den as f64);
        out.frames.push(buf);
        out.times.push(t);
        if t >= end {
            done_early = true;
            break;
        }
    }
    if done_early {
        // Everything needed is read: the rest of the file is not decoded.
        let _ = child.kill();
    }
    drop(stdout);
    let status = child
        .wait()
        .map_err(|e| ffmpeg_err(path, format!("waiting for ffmpeg: {e}")))?;
    let rest = log.join().unwrap_or_default();
    if !done_early && !status.success() {
        return Err(ffmpeg_err(
            path,
            format!("exited with {status}: {}", rest.join(" | ")),
        ));
    }
    Ok(out)
}

/// Read exactly `buf.len()` bytes; Ok(false) at a clean end of stream before any byte.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<bool> {
    let mut got = 0;
    while got < buf.len() {
        let k = r.read(&mut buf[got..])?;
        if k == 0 {
            if got == 0 {
                return Ok(false);
            }
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                format!("a frame cut short after {got} of {} bytes", buf.len()),
            ));
        }
        got += k;
    }
    Ok(true)
}

/// The index of the frame lerobot returns for `query` (seconds), or the distance to the nearest
/// frame when it is not within `tolerance`. Distances are f32, as in lerobot (torch's default
/// dtype), and ties go to the earlier frame, as `torch.min` does.
pub fn nearest(times: &[f64], query: f64, tolerance: f64) -> Result<usize, f32> {
    let q = query as f32;
    let mut best: Option<(usize, f32)> = None;
    for (i, &t) in times.iter().enumerate() {
        let d = (q - t as f32).abs();
        if best.is_none_or(|(_, b)| d < b) {
            best = Some((i, d));
        }
    }
    match best {
        Some((i, d)) if d < tolerance as f32 => Ok(i),
        Some((_, d)) => Err(d),
        None => Err(f32::INFINITY),
    }
}

/// A video codec for writing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Codec {
    /// AV1 through SVT-AV1, lerobot's default (`libsvtav1`, crf 30, preset 12, GOP 2).
    Av1,
    /// H.264 through x264 (crf 30, GOP 2), which every player reads.
    H264,
}

impl Codec {
    /// The name `meta/info.json` records (`video.codec`).
    pub fn info_name(self) -> &'static str {
        match self {
            Codec::Av1 => "av1",
            Codec::H264 => "h264",
        }
    }
}

/// An FFmpeg process encoding rgb24 frames fed one by one into an MP4 at `path` (written under a
/// temporary name and renamed by [`Encoder::finish`]).
pub struct Encoder {
    child: Child,
    tmp: PathBuf,
    path: PathBuf,
    log: PathBuf,
    frame_bytes: usize,
}

impl Encoder {
    pub fn start(
        ffmpeg: &Ffmpeg,
        path: &Path,
        (height, width): (usize, usize),
        fps: f64,
        codec: Codec,
    ) -> Result<Self, LerobotError> {
        let dir = path.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir).map_err(|source| LerobotError::Io {
            path: dir.into(),
            source,
        })?;
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = dir.join(format!(".{name}.tmp-{}.mp4", std::process::id()));
        let log = dir.join(format!(".{name}.log-{}", std::process::id()));
        let logf = std::fs::File::create(&log).map_err(|source| LerobotError::Io {
            path: log.clone(),
            source,
        })?;
        // lerobot's encode_video_frames options (`_get_codec_options`): GOP 2, crf 30, SVT preset 12.
        let codec_args: &[&str] = match codec {
            Codec::Av1 => &[
                "-c:v",
                "libsvtav1",
                "-g",
                "2",
                "-crf",
                "30",
                "-preset",
                "12",
            ],
            Codec::H264 => &["-c:v", "libx264", "-g", "2", "-crf", "30"],
        };
        let child = ffmpeg
            .command()
            .args([
                "-loglevel",
                "error",
                "-y",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
                "-s",
            ])
            .arg(format!("{width}x{height}"))
            .arg("-r")
            .arg(format!("{fps}"))
            .args(["-i", "pipe:0"])
            .args(codec_args)
            .args(["-pix_fmt", "yuv420p", "-f", "mp4"])
            .arg(&tmp)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(logf)
            .spawn()
            .map_err(|e| ffmpeg_err(path, format!("cannot run {}: {e}", ffmpeg.path.display())))?;
        Ok(Self {
            child,
            tmp,
            path: path.into(),
            log,
            frame_bytes: height * width * 3,
        })
    }

    /// Feed frames (row-major RGB, back to back).
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), LerobotError> {
        if rgb.len() % self.frame_bytes != 0 {
            return Err(ffmpeg_err(
                &self.path,
                format!(
                    "{} bytes are not whole frames of {}",
                    rgb.len(),
                    self.frame_bytes
                ),
            ));
        }
        let stdin = self.child.stdin.as_mut().expect("piped");
        stdin.write_all(rgb).map_err(|e| {
            let log = std::fs::read_to_string(&self.log).unwrap_or_default();
            ffmpeg_err(
                &self.path,
                format!("encoder stopped ({e}): {}", log.trim().replace('\n', " | ")),
            )
        })
    }

    /// Close the input, wait for the encoder and move the file into place.
    pub fn finish(mut self) -> Result<(), LerobotError> {
        drop(self.child.stdin.take());
        let status = self
            .child
            .wait()
            .map_err(|e| ffmpeg_err(&self.path, format!("waiting for ffmpeg: {e}")))?;
        let log = std::fs::read_to_string(&self.log).unwrap_or_default();
        let _ = std::fs::remove_file(&self.log);
        if !status.success() {
            let _ = std::fs::remove_file(&self.tmp);
            return Err(ffmpeg_err(
                &self.path,
                format!("exited with {status}: {}", log.trim().replace('\n', " | ")),
            ));
        }
        std::fs::rename(&self.tmp, &self.path).map_err(|source| LerobotError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        // An encoder dropped without finish (an error elsewhere) leaves nothing behind.
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        let _ = std::fs::remove_file(&self.tmp);
        let _ = std::fs::remove_file(&self.log);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_frame_within_tolerance_as_lerobot() {
        let times: Vec<f64> = (0..10).map(|i| i as f64 / 10.0).collect();
        assert_eq!(nearest(&times, 0.3, TOLERANCE_S), Ok(3));
        assert_eq!(nearest(&times, 0.30005, TOLERANCE_S), Ok(3));
        assert!(nearest(&times, 0.35, TOLERANCE_S).is_err());
        assert!(nearest(&times, 1.2, TOLERANCE_S).is_err());
        assert_eq!(nearest(&times, 0.35, 0.1), Ok(3));
    }
}
