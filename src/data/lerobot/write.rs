//! Writing storm episodes as a LeRobot v3 dataset that lerobot's `LeRobotDataset(repo_id, root=OUT)`
//! loads: the layout of [`super`], one data file and one video file per camera (lerobot starts a new
//! file past 100 MB of data or 200 MB of video; its reader takes either), no per-episode `stats/*`
//! columns (lerobot's loader drops them), and `meta/stats.json` over every frame.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, StringArray, StructArray,
};
use arrow_schema::{DataType, Field};

use super::video::{Codec, Encoder, Ffmpeg};
use super::{table, LerobotError, CODEBASE_VERSION};
use crate::data::episodes::EpisodeStore;

/// An episode's row of the episodes table: index, task, length, first frame's global index, and
/// its video columns.
type EpisodeRow = (
    i64,
    String,
    usize,
    usize,
    serde_json::Map<String, serde_json::Value>,
);

/// How [`export`] stores frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExportOptions {
    pub codec: Codec,
    /// Store cameras as `image` features (PNG per frame in the parquet table, exact) instead of
    /// video.
    pub lossless: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            codec: Codec::Av1,
            lossless: false,
        }
    }
}

/// What [`export`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportReport {
    pub episodes: usize,
    pub frames: usize,
    pub tasks: usize,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> LerobotError + '_ {
    move |source| LerobotError::Io {
        path: path.into(),
        source,
    }
}

/// Per-feature statistics as lerobot's `meta/stats.json` holds them.
#[derive(Default)]
struct Column {
    values: Vec<f64>,
    width: usize,
}

impl Column {
    /// min, max, mean, std (population, as numpy), count, and the quantiles lerobot 0.4 writes
    /// (exact order statistics, linearly interpolated as `np.quantile`; lerobot's own are
    /// histogram estimates of the same).
    fn stats(&self) -> serde_json::Value {
        let w = self.width.max(1);
        let n = self.values.len() / w;
        let dim = |i: usize| -> Vec<f64> { (0..n).map(|r| self.values[r * w + i]).collect() };
        let mut out: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for i in 0..w {
            let mut v = dim(i);
            let mean = v.iter().sum::<f64>() / n.max(1) as f64;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
            v.sort_by(|a, b| a.total_cmp(b));
            let q = |p: f64| {
                if v.is_empty() {
                    return 0.0;
                }
                let pos = p * (v.len() - 1) as f64;
                let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
                v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
            };
            out.entry("min")
                .or_default()
                .push(*v.first().unwrap_or(&0.0));
            out.entry("max")
                .or_default()
                .push(*v.last().unwrap_or(&0.0));
            out.entry("mean").or_default().push(mean);
            out.entry("std").or_default().push(var.sqrt());
            for (k, p) in [
                ("q01", 0.01),
                ("q10", 0.10),
                ("q50", 0.50),
                ("q90", 0.90),
                ("q99", 0.99),
            ] {
                out.entry(k).or_default().push(q(p));
            }
        }
        let mut m = serde_json::Map::new();
        for (k, v) in out {
            m.insert(k.into(), serde_json::json!(v));
        }
        m.insert("count".into(), serde_json::json!([n]));
        serde_json::Value::Object(m)
    }
}

/// An image column's statistics would hold every pixel: they are accumulated per channel as
/// counts of the 256 values instead.
struct PixelHistogram {
    counts: [[u64; 256]; 3],
    frames: usize,
}

impl PixelHistogram {
    fn new() -> Self {
        Self {
            counts: [[0; 256]; 3],
            frames: 0,
        }
    }

    fn push(&mut self, rgb: &[u8], frames: usize) {
        for px in rgb.chunks_exact(3) {
            for (counts, &v) in self.counts.iter_mut().zip(px) {
                counts[v as usize] += 1;
            }
        }
        self.frames += frames;
    }

    /// As [`Column::stats`] over the values / 255, per channel, shaped (3, 1, 1).
    fn stats(&self) -> serde_json::Value {
        let mut out: BTreeMap<&str, Vec<serde_json::Value>> = BTreeMap::new();
        for c in 0..3 {
            let h = &self.counts[c];
            let n: u64 = h.iter().sum();
            let x = |v: usize| v as f64 / 255.0;
            let mean = (0..256).map(|v| h[v] as f64 * x(v)).sum::<f64>() / n.max(1) as f64;
            let var = (0..256)
                .map(|v| h[v] as f64 * (x(v) - mean).powi(2))
                .sum::<f64>()
                / n.max(1) as f64;
            // The k-th smallest value (0-based) from the counts.
            let kth = |k: u64| {
                let mut seen = 0;
                for (v, &c) in h.iter().enumerate() {
                    seen += c;
                    if seen > k {
                        return x(v);
                    }
                }
                1.0
            };
            let q = |p: f64| {
                if n == 0 {
                    return 0.0;
                }
                let pos = p * (n - 1) as f64;
                let (lo, hi) = (pos.floor() as u64, pos.ceil() as u64);
                kth(lo) + (kth(hi) - kth(lo)) * (pos - lo as f64)
            };
            let min = h.iter().position(|&c| c > 0).map_or(0.0, x);
            let max = h.iter().rposition(|&c| c > 0).map_or(0.0, x);
            for (k, v) in [
                ("min", min),
                ("max", max),
                ("mean", mean),
                ("std", var.sqrt()),
                ("q01", q(0.01)),
                ("q10", q(0.10)),
                ("q50", q(0.50)),
                ("q90", q(0.90)),
                ("q99", q(0.99)),
            ] {
                out.entry(k).or_default().push(serde_json::json!([[v]]));
            }
        }
        let mut m = serde_json::Map::new();
        for (k, v) in out {
            m.insert(k.into(), serde_json::Value::Array(v));
        }
        m.insert("count".into(), serde_json::json!([self.frames]));
        serde_json::Value::Object(m)
    }
}

fn f32_list(values: &[f32], width: usize) -> ArrayRef {
    Arc::new(FixedSizeListArray::new(
        Arc::new(Field::new("element", DataType::Float32, true)),
        width as i32,
        Arc::new(Float32Array::from(values.to_vec())),
        None,
    ))
}

fn f64_list(values: &[f64], width: usize) -> ArrayRef {
    Arc::new(FixedSizeListArray::new(
        Arc::new(Field::new("element", DataType::Float64, true)),
        width as i32,
        Arc::new(Float64Array::from(values.to_vec())),
        None,
    ))
}

fn feature(dtype: &str, shape: &[usize], names: serde_json::Value) -> serde_json::Value {
    serde_json::json!({"dtype": dtype, "shape": shape, "names": names})
}

/// Write the storm episode dataset `from` as a LeRobot v3 dataset at `out`. `out` is built under
/// a temporary name and renamed into place; an existing `out` is replaced only when it is a LeRobot
/// dataset (a rerun), never another folder. `ffmpeg` is needed unless `opts.lossless`.
pub fn export(
    from: &Path,
    out: &Path,
    opts: &ExportOptions,
    ffmpeg: Option<&Ffmpeg>,
) -> Result<ExportReport, LerobotError> {
    let store = EpisodeStore::open(from)?;
    if store.is_empty() {
        return Err(LerobotError::Format {
            path: from.into(),
            message: "no episodes to export".into(),
        });
    }
    if out.exists() && super::read::read_info(out).is_err() {
        return Err(LerobotError::Format {
            path: out.into(),
            message: "exists and is not a LeRobot dataset: refusing to replace it".into(),
        });
    }
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let result = write_dataset(&store, &tmp, opts, ffmpeg).and_then(|report| {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        if out.exists() {
            std::fs::rename(out, &old).map_err(io(out))?;
        }
        std::fs::rename(&tmp, out).map_err(io(out))?;
        let _ = std::fs::remove_dir_all(&old);
        Ok(report)
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn write_dataset(
    store: &EpisodeStore,
    root: &Path,
    opts: &ExportOptions,
    ffmpeg: Option<&Ffmpeg>,
) -> Result<ExportReport, LerobotError> {
    let info = &store.info;
    let fps = info.fps as f64;
    let dim = |name: &str| {
        info.features
            .get(name)
            .map_or(0, |f| f.shape.iter().product::<usize>())
    };
    let (p, s, a) = (
        dim("observation.state"),
        dim("observation.environment_state"),
        dim("action"),
    );
    let cams: Vec<(String, String)> = info
        .cameras
        .iter()
        .map(|c| (c.clone(), format!("observation.images.{c}")))
        .collect();
    let hw = cams
        .first()
        .and_then(|(_, k)| info.features.get(k))
        .map(|f| (f.shape[0], f.shape[1]))
        .unwrap_or((0, 0));
    let ffmpeg = if opts.lossless || cams.is_empty() {
        None
    } else {
        Some(ffmpeg.ok_or_else(|| LerobotError::NoFfmpeg { tried: vec![] })?)
    };

    let video_rel = |key: &str| format!("videos/{key}/chunk-000/file-000.mp4");
    let mut encoders = Vec::new();
    if let Some(ff) = ffmpeg {
        for (_, key) in &cams {
            encoders.push(Encoder::start(
                ff,
                &root.join(video_rel(key)),
                hw,
                fps,
                opts.codec,
            )?);
        }
    }
    let (mut state, mut env, mut action) = (Vec::new(), Vec::new(), Vec::new());
    let (mut reward, mut success, mut timestamp) = (Vec::new(), Vec::new(), Vec::new());
    let (mut frame_index, mut episode_index, mut index, mut task_index) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut png: Vec<Vec<Vec<u8>>> = vec![Vec::new(); cams.len()];
    let mut hist: Vec<PixelHistogram> = cams.iter().map(|_| PixelHistogram::new()).collect();
    let mut tasks: Vec<String> = Vec::new();
    let mut episodes: Vec<EpisodeRow> = Vec::new();
    let mut total = 0usize;
    for i in 0..store.len() {
        let path = store.path(i).expect("index in range");
        let ep = store.load(i)?;
        let t = ep.meta.length;
        let rows = |name: &str| -> Result<Vec<f64>, LerobotError> {
            let x = ep.tensor(name)?;
            let flat = x
                .to_dtype(candle_core::DType::F64)
                .and_then(|x| x.flatten_all())
                .and_then(|x| x.to_vec1::<f64>())
                .map_err(|e| LerobotError::Format {
                    path: path.clone(),
                    message: format!("`{name}`: {e}"),
                })?;
            Ok(flat)
        };
        let f32_rows = |name: &str, width: usize| -> Result<Vec<f32>, LerobotError> {
            let x = ep.tensor(name)?;
            let v: Vec<f32> = x
                .flatten_all()
                .and_then(|x| x.to_vec1::<f32>())
                .map_err(|e| LerobotError::Format {
                    path: path.clone(),
                    message: format!("`{name}`: {e}"),
                })?;
            if v.len() != t * width {
                return Err(LerobotError::Shape {
                    path: path.clone(),
                    feature: name.into(),
                    declared: vec![width],
                    found: format!("{} values for {t} steps", v.len()),
                });
            }
            Ok(v)
        };
        state.extend(f32_rows("observation.state", p)?);
        action.extend(f32_rows("action", a)?);
        if s > 0 {
            let e = rows("observation.environment_state")?;
            if e.len() != t * s {
                return Err(LerobotError::Shape {
                    path: path.clone(),
                    feature: "observation.environment_state".into(),
                    declared: vec![s],
                    found: format!("{} values for {t} steps", e.len()),
                });
            }
            env.extend(e);
        }
        reward.extend(f32_rows("next.reward", 1)?);
        success.extend(rows("next.success")?.into_iter().map(|x| x != 0.0));
        let task = tasks
            .iter()
            .position(|x| *x == ep.meta.instruction)
            .unwrap_or_else(|| {
                tasks.push(ep.meta.instruction.clone());
                tasks.len() - 1
            });
        for k in 0..t {
            // As lerobot's add_frame: frame_index / fps in f64, stored as float32.
            timestamp.push((k as f64 / fps) as f32);
            frame_index.push(k as i64);
            episode_index.push(i as i64);
            index.push((total + k) as i64);
            task_index.push(task as i64);
        }
        let mut row = serde_json::Map::new();
        for (c, (cam, key)) in cams.iter().enumerate() {
            let imgs = ep.images(cam)?;
            let data: Vec<u8> =
                imgs.flatten_all()
                    .and_then(|x| x.to_vec1())
                    .map_err(|e| LerobotError::Format {
                        path: path.clone(),
                        message: format!("`{key}`: {e}"),
                    })?;
            hist[c].push(&data, t);
            if opts.lossless {
                let enc = crate::data::frames::encode(&data, &[t, hw.0, hw.1, 3]).map_err(|e| {
                    LerobotError::Format {
                        path: path.clone(),
                        message: format!("`{key}`: {e}"),
                    }
                })?;
                for k in 0..t {
                    png[c].push(
                        enc.bytes[enc.offsets[k] as usize..enc.offsets[k + 1] as usize].to_vec(),
                    );
                }
            } else {
                encoders[c].push(&data)?;
                // Episodes follow each other in the file, at one frame per 1/fps.
                row.insert(
                    format!("videos/{key}/from_timestamp"),
                    serde_json::json!(total as f64 / fps),
                );
                row.insert(
                    format!("videos/{key}/to_timestamp"),
                    serde_json::json!((total + t) as f64 / fps),
                );
            }
        }
        episodes.push((i as i64, ep.meta.instruction.clone(), t, total, row));
        total += t;
    }
    for e in encoders {
        e.finish()?;
    }

    // meta/info.json
    let mut features = serde_json::Map::new();
    for (_, key) in &cams {
        let mut f = feature(
            if opts.lossless { "image" } else { "video" },
            &[hw.0, hw.1, 3],
            serde_json::json!(["height", "width", "channels"]),
        );
        if !opts.lossless {
            f["info"] = serde_json::json!({
                "video.height": hw.0, "video.width": hw.1, "video.codec": opts.codec.info_name(),
                "video.pix_fmt": "yuv420p", "video.is_depth_map": false, "video.fps": fps_value(fps),
                "video.channels": 3, "has_audio": false
            });
        }
        features.insert(key.clone(), f);
    }
    features.insert(
        "observation.state".into(),
        feature("float32", &[p], serde_json::Value::Null),
    );
    if s > 0 {
        features.insert(
            "observation.environment_state".into(),
            feature("float64", &[s], serde_json::Value::Null),
        );
    }
    features.insert(
        "action".into(),
        feature("float32", &[a], serde_json::Value::Null),
    );
    features.insert(
        "next.reward".into(),
        feature("float32", &[1], serde_json::Value::Null),
    );
    features.insert(
        "next.success".into(),
        feature("bool", &[1], serde_json::Value::Null),
    );
    features.insert(
        "timestamp".into(),
        feature("float32", &[1], serde_json::Value::Null),
    );
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), feature("int64", &[1], serde_json::Value::Null));
    }
    let n_ep = episodes.len();
    let info_json = serde_json::json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": info.env,
        "total_episodes": n_ep,
        "total_frames": total,
        "total_tasks": tasks.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps_value(fps),
        "splits": {"train": format!("0:{n_ep}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": if opts.lossless || cams.is_empty() { serde_json::Value::Null } else {
            serde_json::json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4") },
        "features": features,
    });
    write_json(&root.join("meta/info.json"), &info_json)?;

    // data/chunk-000/file-000.parquet: exactly the non-video features, as lerobot's loader casts.
    let mut cols: Vec<(String, ArrayRef)> = Vec::new();
    for (c, (_, key)) in cams.iter().enumerate().filter(|_| opts.lossless) {
        let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(png[c].iter()));
        let paths: ArrayRef = Arc::new(StringArray::from(vec![None::<&str>; total]));
        let st = StructArray::from(vec![
            (Arc::new(Field::new("bytes", DataType::Binary, true)), bytes),
            (Arc::new(Field::new("path", DataType::Utf8, true)), paths),
        ]);
        cols.push((key.clone(), Arc::new(st)));
    }
    cols.push(("observation.state".into(), f32_list(&state, p)));
    if s > 0 {
        cols.push(("observation.environment_state".into(), f64_list(&env, s)));
    }
    cols.push(("action".into(), f32_list(&action, a)));
    cols.push((
        "next.reward".into(),
        Arc::new(Float32Array::from(reward.clone())),
    ));
    cols.push((
        "next.success".into(),
        Arc::new(BooleanArray::from(success.clone())),
    ));
    cols.push((
        "timestamp".into(),
        Arc::new(Float32Array::from(timestamp.clone())),
    ));
    cols.push((
        "frame_index".into(),
        Arc::new(Int64Array::from(frame_index.clone())),
    ));
    cols.push((
        "episode_index".into(),
        Arc::new(Int64Array::from(episode_index.clone())),
    ));
    cols.push(("index".into(), Arc::new(Int64Array::from(index.clone()))));
    cols.push((
        "task_index".into(),
        Arc::new(Int64Array::from(task_index.clone())),
    ));
    table::write(
        &root.join("data/chunk-000/file-000.parquet"),
        cols,
        HashMap::new(),
    )?;

    // meta/episodes/chunk-000/file-000.parquet
    let mut tasks_b = ListBuilder::new(StringBuilder::new());
    for (_, task, ..) in &episodes {
        tasks_b.values().append_value(task);
        tasks_b.append(true);
    }
    let ints = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
        Arc::new(Int64Array::from(episodes.iter().map(f).collect::<Vec<_>>()))
    };
    let mut ecols: Vec<(String, ArrayRef)> = vec![
        ("episode_index".into(), ints(&|e| e.0)),
        ("tasks".into(), Arc::new(tasks_b.finish())),
        ("length".into(), ints(&|e| e.2 as i64)),
        ("data/chunk_index".into(), ints(&|_| 0)),
        ("data/file_index".into(), ints(&|_| 0)),
        ("dataset_from_index".into(), ints(&|e| e.3 as i64)),
        ("dataset_to_index".into(), ints(&|e| (e.3 + e.2) as i64)),
    ];
    if !opts.lossless {
        for (_, key) in &cams {
            ecols.push((format!("videos/{key}/chunk_index"), ints(&|_| 0)));
            ecols.push((format!("videos/{key}/file_index"), ints(&|_| 0)));
            for end in ["from_timestamp", "to_timestamp"] {
                let name = format!("videos/{key}/{end}");
                let v: Vec<f64> = episodes
                    .iter()
                    .map(|e| e.4[&name].as_f64().unwrap_or(0.0))
                    .collect();
                ecols.push((name, Arc::new(Float64Array::from(v))));
            }
        }
    }
    ecols.push(("meta/episodes/chunk_index".into(), ints(&|_| 0)));
    ecols.push(("meta/episodes/file_index".into(), ints(&|_| 0)));
    table::write(
        &root.join("meta/episodes/chunk-000/file-000.parquet"),
        ecols,
        HashMap::new(),
    )?;

    // meta/tasks.parquet: the task string is the pandas index, as `pd.DataFrame.to_parquet` writes.
    let pandas = serde_json::json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "storm", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    table::write(
        &root.join("meta/tasks.parquet"),
        vec![
            (
                "task_index".into(),
                Arc::new(Int64Array::from(
                    (0..tasks.len() as i64).collect::<Vec<_>>(),
                )),
            ),
            (
                "__index_level_0__".into(),
                Arc::new(StringArray::from(tasks.clone())),
            ),
        ],
        HashMap::from([("pandas".to_string(), pandas.to_string())]),
    )?;

    // meta/stats.json
    let col = |values: Vec<f64>, width: usize| Column { values, width };
    let mut stats = serde_json::Map::new();
    for (c, (_, key)) in cams.iter().enumerate() {
        stats.insert(key.clone(), hist[c].stats());
    }
    stats.insert(
        "observation.state".into(),
        col(state.iter().map(|&x| x as f64).collect(), p).stats(),
    );
    if s > 0 {
        stats.insert("observation.environment_state".into(), col(env, s).stats());
    }
    stats.insert(
        "action".into(),
        col(action.iter().map(|&x| x as f64).collect(), a).stats(),
    );
    stats.insert(
        "next.reward".into(),
        col(reward.iter().map(|&x| x as f64).collect(), 1).stats(),
    );
    stats.insert(
        "next.success".into(),
        col(success.iter().map(|&x| x as u8 as f64).collect(), 1).stats(),
    );
    stats.insert(
        "timestamp".into(),
        col(timestamp.iter().map(|&x| x as f64).collect(), 1).stats(),
    );
    for (k, v) in [
        ("frame_index", &frame_index),
        ("episode_index", &episode_index),
        ("index", &index),
        ("task_index", &task_index),
    ] {
        stats.insert(
            k.into(),
            col(v.iter().map(|&x| x as f64).collect(), 1).stats(),
        );
    }
    write_json(
        &root.join("meta/stats.json"),
        &serde_json::Value::Object(stats),
    )?;
    Ok(ExportReport {
        episodes: n_ep,
        frames: total,
        tasks: tasks.len(),
    })
}

/// fps as lerobot writes it: an integer when it is one.
fn fps_value(fps: f64) -> serde_json::Value {
    if fps.fract() == 0.0 {
        serde_json::json!(fps as i64)
    } else {
        serde_json::json!(fps)
    }
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), LerobotError> {
    let text = serde_json::to_string_pretty(v).expect("json");
    crate::util::fs::atomic_write(path, text.as_bytes()).map_err(io(path))
}
