//! `storm data`: look into datasets on disk. `storm data inspect` decodes every image and mask of a
//! COCO, VG-COCO or VOC dataset, prints a summary (images, objects, names), and with `--dump` writes
//! each decoded instance mask as a u8 H×W tensor, for comparison with other tools (pycocotools).
//! `storm data import` brings LIBERO/robomimic HDF5 files or LeRobot v3 datasets into storm's episode
//! format; `storm data export --lerobot` writes episodes as a LeRobot v3 dataset (`data::lerobot`).

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};

use crate::data::{Dataset, Format, Mask};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: DataCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum DataCommand {
    /// Decode a dataset, print a summary and optionally dump its instance masks.
    Inspect(InspectArgs),
    /// Import LIBERO / robomimic HDF5 demonstrations (`data/demo_<i>`) into an episode dataset
    /// (success comes from the rewards; LIBERO's files: assumed successful), or a LeRobot v3
    /// dataset (`--lerobot`).
    Import(ImportArgs),
    /// Write an episode dataset as a LeRobot v3 dataset that lerobot's `LeRobotDataset` loads.
    Export(ExportArgs),
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The LeRobot dataset folder to write (replaced when it is one already).
    #[arg(long)]
    pub lerobot: PathBuf,
    /// The episode dataset to export (`storm collect`, `storm data import`).
    #[arg(long)]
    pub from: PathBuf,
    /// Video codec of the camera streams.
    #[arg(long, value_enum, default_value = "av1")]
    pub codec: CodecArg,
    /// Store frames exactly, as PNG `image` features, instead of video.
    #[arg(long)]
    pub lossless: bool,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["hdf5", "lerobot"])))]
pub struct ImportArgs {
    /// A demonstration file with observations: LIBERO's (scripts/create_dataset.py) or
    /// robomimic's own (dataset_states_to_obs.py, image observations).
    #[arg(long)]
    pub hdf5: Option<PathBuf>,
    /// A LeRobot v3 dataset: a folder, or a hub id `org/name` in the local Hugging Face cache.
    #[arg(long)]
    pub lerobot: Option<PathBuf>,
    /// Episode dataset folder (created, or extended when its settings match).
    #[arg(long)]
    pub out: PathBuf,
    /// Task name (default: the file's BDDL name, else its instruction or env name, else the
    /// file name without `_demo.hdf5`).
    #[arg(long)]
    pub task: Option<String>,
    /// Keep the frames as stored (robosuite's "opengl" files hold them upside down) instead of
    /// turning them upright.
    #[arg(long)]
    pub as_stored: bool,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

/// Video codecs of `storm data export --lerobot`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CodecArg {
    /// AV1 through SVT-AV1, lerobot's default (crf 30, preset 12, GOP 2).
    Av1,
    /// H.264 through x264 (crf 30, GOP 2), which every player reads.
    H264,
}

/// Dataset formats `storm data` understands; new formats add a variant here and an arm in `run`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    /// COCO instances JSON + image folder.
    Coco,
    /// Webdataset tar shards in CTRL-O's VG-COCO layout (a .tar or a folder of them).
    Vgcoco,
    /// PASCAL VOC 2012 segmentation layout.
    Voc,
    /// An episode dataset written by `storm collect` / `storm data import`.
    Episodes,
}

#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    /// The dataset's format.
    #[arg(long, value_enum)]
    pub format: FormatArg,
    /// Dataset root (COCO/VOC folder; VG-COCO shard or folder of shards).
    #[arg(long)]
    pub root: PathBuf,
    /// COCO: the instances JSON (default ROOT/instances.json or ROOT/annotations/instances_*.json).
    /// VOC: the image-set list (default ROOT/ImageSets/Segmentation/val.txt).
    #[arg(long)]
    pub ann: Option<PathBuf>,
    /// Write every decoded instance mask (u8 H×W) to this .safetensors file: `ann_<annotation id>`
    /// for COCO (crowd regions included), `<image id>_<instance index>` for VG-COCO and VOC.
    #[arg(long)]
    pub dump: Option<PathBuf>,
    /// Only the first N images.
    #[arg(long)]
    pub limit: Option<usize>,
}

pub fn run(args: Args, python_venv: Option<&std::path::Path>) -> Result<()> {
    match args.command {
        DataCommand::Inspect(a) => match a.format {
            FormatArg::Coco => inspect_images(a, Format::Coco),
            FormatArg::Vgcoco => inspect_images(a, Format::VgCoco),
            FormatArg::Voc => inspect_images(a, Format::Voc),
            FormatArg::Episodes => {
                print!("{}", crate::data::episodes::summarize(&a.root)?);
                Ok(())
            }
        },
        DataCommand::Import(ImportArgs {
            lerobot: Some(spec),
            out,
            ..
        }) => {
            use crate::data::lerobot;
            let root = lerobot::resolve(&spec)?;
            let ffmpeg = ffmpeg_if(lerobot::read::needs_ffmpeg(&root), python_venv)?;
            let r = lerobot::import(&root, &out, ffmpeg.as_ref())?;
            println!(
                "imported {} episodes ({} frames, cameras {}) from {} into {}",
                r.episodes,
                r.frames,
                r.cameras.join(", "),
                root.display(),
                out.display()
            );
            Ok(())
        }
        DataCommand::Export(a) => {
            let ffmpeg = ffmpeg_if(!a.lossless, python_venv)?;
            let opts = crate::data::lerobot::ExportOptions {
                codec: match a.codec {
                    CodecArg::Av1 => crate::data::lerobot::Codec::Av1,
                    CodecArg::H264 => crate::data::lerobot::Codec::H264,
                },
                lossless: a.lossless,
            };
            let r = crate::data::lerobot::export(&a.from, &a.lerobot, &opts, ffmpeg.as_ref())?;
            println!(
                "exported {} episodes ({} frames, {} tasks) to {}",
                r.episodes,
                r.frames,
                r.tasks,
                a.lerobot.display()
            );
            Ok(())
        }
        DataCommand::Import(a) => {
            let hdf5 = a.hdf5.clone().expect("clap requires --hdf5 or --lerobot");
            // h5py does the reading, so the embedded Python starts first.
            crate::envs::python::start(python_venv)?;
            let opts = crate::envs::hdf5::ImportOptions {
                task: a.task.clone(),
                upright: !a.as_stored,
            };
            let r = crate::envs::hdf5::import_robomimic(&hdf5, &a.out, &opts)?;
            println!(
                "imported {} episodes ({} frames) of `{}` (\"{}\") into {}",
                r.episodes,
                r.frames,
                r.task,
                r.instruction,
                a.out.display()
            );
            Ok(())
        }
    }
}

/// The FFmpeg binary when `needed`, looked up in the simulators' venv too.
pub fn ffmpeg_if(
    needed: bool,
    python_venv: Option<&std::path::Path>,
) -> Result<Option<crate::data::lerobot::Ffmpeg>> {
    if !needed {
        return Ok(None);
    }
    let venv = crate::envs::python::resolve_venv(python_venv).ok();
    Ok(Some(crate::data::lerobot::Ffmpeg::locate(venv.as_deref())?))
}

fn mask_tensor(m: &Mask) -> Result<Tensor> {
    Ok(Tensor::from_vec(
        m.data.clone(),
        (m.height, m.width),
        &Device::Cpu,
    )?)
}

/// Image datasets (records with instance masks).
fn inspect_images(args: InspectArgs, format: Format) -> Result<()> {
    let ds = Dataset::open(format, &args.root, args.ann.as_deref())
        .with_context(|| format!("opening {} as {:?}", args.root.display(), args.format))?;
    let n = args.limit.map_or(ds.len(), |l| l.min(ds.len()));

    let mut objects = 0usize;
    let mut empty = 0usize;
    let mut with_ignore = 0usize;
    let mut names: BTreeMap<String, usize> = BTreeMap::new();
    let mut dump: HashMap<String, Tensor> = HashMap::new();
    let pb = crate::util::progress::bar(n as u64, "decoding");
    for i in 0..n {
        let rec = ds.record(i)?;
        objects += rec.masks.len();
        empty += rec.masks.is_empty() as usize;
        with_ignore += (rec.ignore.area() > 0) as usize;
        for name in &rec.names {
            *names.entry(name.clone()).or_default() += 1;
        }
        if args.dump.is_some() {
            match &ds {
                // COCO masks are named by annotation id, crowd regions included, as pycocotools
                // `annToMask` would be asked for them.
                Dataset::Coco(coco) => {
                    for ann in coco.annotations_of(i) {
                        dump.insert(
                            format!("ann_{}", ann.id),
                            mask_tensor(&coco.annotation_mask(ann)?)?,
                        );
                    }
                }
                _ => {
                    for (k, m) in rec.masks.iter().enumerate() {
                        dump.insert(format!("{}_{k}", rec.id), mask_tensor(m)?);
                    }
                }
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();

    // The summary is written in one go; a closed pipe (`| head`) is not an error.
    let mut out = String::new();
    writeln!(out, "{:?} dataset at {}", args.format, args.root.display())?;
    if let Dataset::VgCoco(v) = &ds {
        writeln!(out, "shards: {}", v.shards().len())?;
    }
    writeln!(
        out,
        "images: {n}{}",
        if n < ds.len() {
            format!(" (of {})", ds.len())
        } else {
            String::new()
        }
    )?;
    writeln!(out, "objects: {objects}")?;
    writeln!(out, "images without objects: {empty}")?;
    writeln!(out, "images with ignore regions: {with_ignore}")?;
    writeln!(out, "names: {} distinct", names.len())?;
    let mut by_count: Vec<(&String, &usize)> = names.iter().collect();
    by_count.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
    for (name, count) in by_count {
        writeln!(out, "  {count:>6}  {name}")?;
    }
    if let Some(path) = &args.dump {
        crate::util::fs::save_safetensors(path, &dump)?;
        writeln!(out, "wrote {}: {} masks", path.display(), dump.len())?;
    }
    if let Err(e) = std::io::stdout().lock().write_all(out.as_bytes()) {
        if e.kind() != std::io::ErrorKind::BrokenPipe {
            return Err(e.into());
        }
    }
    Ok(())
}
