//! Dataset readers against the fixtures made with the reference tools (tests/fixtures/README.md):
//! COCO masks equal pycocotools' `annToMask`, VG-COCO fields and channel order, VOC void, noun
//! selection, `storm synth` output read back, `storm data inspect --dump`, and the error messages.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Command;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use storm::data::coco::CocoDataset;
use storm::data::nouns_select::{select_nouns, DEFAULT_SLOTS};
use storm::data::npy::{self, NpyArray};
use storm::data::vgcoco::{index_tar, VgCocoDataset};
use storm::data::voc::{read_palette_indices, VocDataset};
use storm::data::{DataError, Dataset, Format, Mask, FREE_NAME};

fn fixture(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(p)
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("storm-readers-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The members of an `.npz` (a zip of `.npy` files, stored or deflated), parsed through the central
/// directory so that data descriptors do not matter.
fn read_npz(path: &Path) -> HashMap<String, NpyArray> {
    let b = std::fs::read(path).unwrap();
    let u16_at = |o: usize| u16::from_le_bytes([b[o], b[o + 1]]) as usize;
    let u32_at = |o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]) as usize;
    let eocd = (0..=b.len() - 22)
        .rev()
        .find(|&o| u32_at(o) == 0x0605_4b50)
        .expect("zip end record");
    let (entries, mut p) = (u16_at(eocd + 10), u32_at(eocd + 16));
    let mut out = HashMap::new();
    for _ in 0..entries {
        assert_eq!(u32_at(p), 0x0201_4b50, "central directory entry");
        let method = u16_at(p + 10);
        let csize = u32_at(p + 20);
        let (nlen, elen, clen) = (u16_at(p + 28), u16_at(p + 30), u16_at(p + 32));
        let local = u32_at(p + 42);
        let name = String::from_utf8(b[p + 46..p + 46 + nlen].to_vec()).unwrap();
        p += 46 + nlen + elen + clen;
        let start = local + 30 + u16_at(local + 26) + u16_at(local + 28);
        let raw = &b[start..start + csize];
        let bytes = match method {
            0 => raw.to_vec(),
            8 => {
                let mut v = Vec::new();
                flate2::read::DeflateDecoder::new(raw)
                    .read_to_end(&mut v)
                    .unwrap();
                v
            }
            m => panic!("zip method {m}"),
        };
        out.insert(
            name.trim_end_matches(".npy").to_string(),
            npy::parse(&bytes).unwrap(),
        );
    }
    out
}

fn storm(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_storm"))
        .args(args)
        .output()
        .expect("run storm")
}

fn ok_stdout(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "storm failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn coco_mini() -> CocoDataset {
    CocoDataset::open_root(&fixture("coco-mini"), None).unwrap()
}

fn index_of_image(ds: &CocoDataset, id: u64) -> usize {
    ds.images().iter().position(|im| im.id == id).unwrap()
}

// ---------------------------------------------------------------- COCO

#[test]
fn coco_masks_equal_pycocotools_ann_to_mask() {
    let ds = coco_mini();
    let golden = read_npz(&fixture("coco-mini/decoded-masks.npz"));
    assert_eq!(golden.len(), ds.annotations().len());
    for ann in ds.annotations() {
        let g = &golden[&format!("ann_{}", ann.id)];
        let m = ds.annotation_mask(ann).unwrap();
        assert_eq!(g.shape, vec![m.height, m.width], "ann {}", ann.id);
        let diff = g
            .as_u8()
            .unwrap()
            .iter()
            .zip(&m.data)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(
            diff,
            0,
            "ann {} ({:?}): {diff} pixels differ",
            ann.id,
            kind(&ann.segmentation)
        );
    }
}

fn kind(s: &storm::data::coco::Segmentation) -> &'static str {
    use storm::data::coco::{RleCounts, Segmentation};
    match s {
        Segmentation::Polygons(_) => "polygons",
        Segmentation::Rle {
            counts: RleCounts::Compressed(_),
            ..
        } => "compressed RLE",
        Segmentation::Rle {
            counts: RleCounts::Uncompressed(_),
            ..
        } => "uncompressed RLE",
    }
}

#[test]
fn compressed_rle_strings_re_encode_to_the_same_text() {
    use storm::data::coco::{RleCounts, Segmentation};
    use storm::data::rle;
    let ds = coco_mini();
    let mut seen = 0;
    for ann in ds.annotations() {
        if let Segmentation::Rle {
            counts: RleCounts::Compressed(s),
            size,
        } = &ann.segmentation
        {
            let m = ds.annotation_mask(ann).unwrap();
            let again = rle::encode(size[0], size[1], &m.data);
            assert_eq!(&rle::counts_to_string(&again.counts), s, "ann {}", ann.id);
            seen += 1;
        }
    }
    assert!(seen >= 5);
}

#[test]
fn coco_crowd_regions_become_ignore_not_objects() {
    let ds = coco_mini();
    let golden = read_npz(&fixture("coco-mini/decoded-masks.npz"));
    // Image 3 holds crowd annotation 7 and objects 8-11; image 6 crowd 15 and objects 16-19.
    for (image_id, crowd, objects, names) in [
        (
            3u64,
            7u64,
            [8u64, 9, 10, 11],
            ["blue ball", "purple ball", "blue cylinder", "red ball"],
        ),
        (
            6,
            15,
            [16, 17, 18, 19],
            ["blue cube", "red cylinder", "yellow ball", "red ball"],
        ),
    ] {
        let rec = ds.record(index_of_image(&ds, image_id)).unwrap();
        assert_eq!(rec.id, image_id.to_string());
        assert_eq!(rec.names, names);
        assert_eq!(ds.names(index_of_image(&ds, image_id)).unwrap(), names);
        assert_eq!(rec.masks.len(), objects.len());
        for (m, id) in rec.masks.iter().zip(objects) {
            assert_eq!(&m.data, golden[&format!("ann_{id}")].as_u8().unwrap());
        }
        assert_eq!(
            &rec.ignore.data,
            golden[&format!("ann_{crowd}")].as_u8().unwrap()
        );
        assert!(rec.ignore.area() > 1000);
    }
    // Everywhere else the ignore mask is empty, and no crowd category leaks into the objects.
    let total: usize = (0..ds.len())
        .map(|i| ds.record(i).unwrap().masks.len())
        .sum();
    assert_eq!(total, ds.annotations().len() - 2);
    let rec = ds.record(index_of_image(&ds, 2)).unwrap();
    assert_eq!(rec.ignore.area(), 0);
}

#[test]
fn coco_image_without_annotations_is_kept() {
    let ds = Dataset::open(Format::Coco, &fixture("coco-mini"), None).unwrap();
    assert_eq!(ds.len(), 8);
    let recs: Vec<_> = ds.iter().map(|r| r.unwrap()).collect();
    let empty: Vec<_> = recs.iter().filter(|r| r.masks.is_empty()).collect();
    assert_eq!(empty.len(), 1);
    let r = empty[0];
    assert_eq!(r.id, "4");
    assert_eq!((r.image.height, r.image.width), (256, 256));
    assert_eq!(r.ignore, Mask::zeros(256, 256));
    assert!(r.names.is_empty() && r.class_ids.is_empty());
    // Records carry the image at its stated size, and the class ids match the names.
    let coco = coco_mini();
    for (rec, im) in recs.iter().zip(coco.images()) {
        assert_eq!((rec.image.height, rec.image.width), (im.height, im.width));
        for (c, n) in rec.class_ids.iter().zip(&rec.names) {
            assert_eq!(coco.category_name(*c as u64), Some(n.as_str()));
        }
    }
}

// ---------------------------------------------------------------- VG-COCO

fn vg() -> VgCocoDataset {
    VgCocoDataset::open(&fixture("vgcoco-mini/shard-000000.tar")).unwrap()
}

#[test]
fn vgcoco_fields_decode() {
    let ds = vg();
    assert_eq!(ds.len(), 6);
    // A folder of shards opens the same samples.
    let folder = VgCocoDataset::open(&fixture("vgcoco-mini")).unwrap();
    assert_eq!(folder.len(), 6);
    assert_eq!(folder.shards().len(), 1);
    let keys: Vec<&str> = (0..6).map(|i| ds.key(i)).collect();
    assert_eq!(keys, ["1000", "1001", "1002", "1003", "1004", "1005"]);

    // Values read from the shard with Python's tarfile/gzip and a hand .npy parse.
    let s = ds.sample(0).unwrap();
    assert_eq!(
        s.names[..3],
        ["yellow cylinder", "purple cylinder", "other"]
    );
    assert_eq!(s.names.len(), 7);
    assert_eq!(s.instance_category, vec![12, 15]);
    assert_eq!(s.instance_bbox[0], [93.0, 19.0, 128.0, 78.0]);
    assert_eq!(
        s.instance_masks.iter().map(Mask::area).collect::<Vec<_>>(),
        vec![1579, 1035]
    );
    assert_eq!(s.selected_indices, vec![0, 1, -1, -1, -1, -1, -1]);
    assert_eq!(s.contrastive_loss_mask, vec![1, 1, 0, 0, 0, 0, 0]);
    assert_eq!(s.bbox_centroids[0], [110.5, 48.5]);
    assert_eq!(s.bbox_centroids[6], [-1.0, -1.0]);
    let s = ds.sample(1).unwrap();
    assert_eq!(
        s.instance_masks.iter().map(Mask::area).collect::<Vec<_>>(),
        vec![1639, 6846, 1930, 3040, 3600, 741]
    );
    assert_eq!(s.instance_category, vec![13, 13, 12, 1, 13, 15]);

    let mut objects = 0;
    for i in 0..ds.len() {
        let s = ds.sample(i).unwrap();
        let rec = ds.record(i).unwrap();
        objects += rec.masks.len();
        assert_eq!((rec.image.height, rec.image.width), (224, 224));
        assert_eq!(rec.class_ids.len(), rec.masks.len());
        // Every instance is bound to a slot here, so the record names are the slot names in order.
        for (k, &inst) in s.selected_indices.iter().enumerate() {
            if inst >= 0 {
                assert_eq!(rec.names[inst as usize], s.names[k]);
            }
        }
        assert!(rec.names.iter().all(|n| n != FREE_NAME));
        // Masks lie inside their boxes (x1, y1, x2, y2 inclusive pixel corners): mask and box order agree.
        for (m, b) in s.instance_masks.iter().zip(&s.instance_bbox) {
            for y in 0..224 {
                for x in 0..224 {
                    if m.get(y, x) != 0 {
                        let (xf, yf) = (x as f32, y as f32);
                        assert!(
                            xf >= b[0] && xf <= b[2] && yf >= b[1] && yf <= b[3],
                            "sample {i}"
                        );
                    }
                }
            }
        }
    }
    assert_eq!(objects, 24);
}

#[test]
fn vgcoco_images_are_turned_from_bgr_to_rgb() {
    let ds = vg();
    for i in 0..ds.len() {
        let (_, raw) = ds.raw_field(i, "image").unwrap().unwrap();
        let raw = npy::parse(&raw).unwrap();
        assert_eq!(raw.shape, vec![224, 224, 3]);
        let raw = raw.as_u8().unwrap();
        let rec = ds.record(i).unwrap();
        for (y, x) in [(0, 0), (17, 200), (111, 57), (223, 223)] {
            let o = (y * 224 + x) * 3;
            for c in 0..3 {
                assert_eq!(
                    rec.image.data[o + c],
                    raw[o + 2 - c],
                    "sample {i} pixel ({y},{x}) channel {c}"
                );
            }
        }
    }
    // Stored BGR of sample 1000's first pixel is (216, 222, 180) (read with Python).
    let rec = ds.record(0).unwrap();
    assert_eq!(&rec.image.data[..3], &[180, 222, 216]);
}

#[test]
fn truncated_tar_is_an_error_naming_the_file() {
    let dir = temp_dir("tar");
    let full = std::fs::read(fixture("vgcoco-mini/shard-000000.tar")).unwrap();
    let members = index_tar(&fixture("vgcoco-mini/shard-000000.tar")).unwrap();
    assert_eq!(members.len(), 54);

    let cut = dir.join("cut-mid.tar");
    std::fs::write(&cut, &full[..full.len() / 2]).unwrap();
    let err = VgCocoDataset::open(&cut).unwrap_err();
    assert!(matches!(err, DataError::Tar { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains(&cut.display().to_string()) && msg.contains("ends at byte"),
        "{msg}"
    );

    // Cut exactly before a header: every member present is whole, yet the archive is incomplete.
    let last = members.last().unwrap();
    let at_header = dir.join("cut-header.tar");
    std::fs::write(&at_header, &full[..(last.offset - 512) as usize]).unwrap();
    let msg = VgCocoDataset::open(&at_header).unwrap_err().to_string();
    assert!(
        msg.contains("cut-header.tar") && msg.contains("end-of-archive"),
        "{msg}"
    );

    // Not a tar at all.
    let junk = dir.join("junk.tar");
    std::fs::write(&junk, vec![7u8; 2048]).unwrap();
    let msg = VgCocoDataset::open(&junk).unwrap_err().to_string();
    assert!(
        msg.contains("junk.tar") && msg.contains("checksum"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------- VOC

#[test]
fn voc_void_becomes_ignore_and_instances_get_their_class() {
    let ds = VocDataset::open(&fixture("voc-mini"), None).unwrap();
    assert_eq!(ds.len(), 5);
    // (instance, class) pixel counts read from the PNGs with a hand PNG decoder in Python.
    let expected: [(&[u32], &[usize], usize); 5] = [
        (&[11, 6], &[2233, 501], 684),
        (&[5, 10, 15], &[1917, 4593, 2068], 1214),
        (&[11], &[3769], 580),
        (&[2], &[1917], 420),
        (&[11, 2, 13], &[4190, 3616, 2393], 1160),
    ];
    for (i, (classes, areas, void)) in expected.iter().enumerate() {
        let rec = ds.record(i).unwrap();
        assert_eq!(rec.class_ids, *classes, "image {i}");
        assert_eq!(rec.masks.iter().map(Mask::area).collect::<Vec<_>>(), *areas);
        assert_eq!(rec.ignore.area(), *void);
        let id = &ds.ids()[i];
        let (_, _, obj) =
            read_palette_indices(&fixture(&format!("voc-mini/SegmentationObject/{id}.png")))
                .unwrap();
        for (p, &o) in obj.iter().enumerate() {
            assert_eq!(rec.ignore.data[p], (o == 255) as u8);
            assert!(rec.masks.iter().all(|m| m.data[p] == 0) || o != 255);
        }
    }
    let rec = ds.record(0).unwrap();
    assert_eq!(rec.names, ["diningtable", "bus"]);
    assert_eq!(rec.id, "2012_000000");
}

// ---------------------------------------------------------------- nouns

#[test]
fn noun_selection_follows_ctrl_o() {
    // Six named instances (VG-COCO sample 1001): all conditioned, in order, one free slot.
    let rec = vg().record(1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let s = select_nouns(&rec.names, DEFAULT_SLOTS, &mut rng);
    assert_eq!(s.instances, vec![0, 1, 2, 3, 4, 5]);
    assert_eq!(s.num_free(), 1);
    assert_eq!(s.slot_names()[6], FREE_NAME);

    // Twelve instances: seven distinct ones, no free slot, the same for the same seed.
    let names: Vec<String> = (0..12).map(|i| format!("object {i}")).collect();
    let pick =
        |seed: u64| select_nouns(&names, DEFAULT_SLOTS, &mut ChaCha8Rng::seed_from_u64(seed));
    let a = pick(42);
    assert_eq!(a.num_conditioned(), 7);
    assert_eq!(a.num_free(), 0);
    let mut u = a.instances.clone();
    u.sort_unstable();
    u.dedup();
    assert_eq!(u.len(), 7, "repeated instance in {:?}", a.instances);
    assert_eq!(pick(42), a);
    assert_eq!(a.selected_indices().iter().filter(|&&i| i == -1).count(), 0);
    // Different seeds give different draws (not a fixed subset).
    let distinct: std::collections::HashSet<Vec<usize>> =
        (0..10).map(|s| pick(s).instances).collect();
    assert!(distinct.len() > 5, "{distinct:?}");
    // Over many draws every instance gets chosen: sampling is over all of them.
    let mut hit = [false; 12];
    for s in 0..50 {
        for i in pick(s).instances {
            hit[i] = true;
        }
    }
    assert!(hit.iter().all(|&h| h));
}

// ---------------------------------------------------------------- synth

#[test]
fn synth_output_reads_back_through_the_coco_reader() {
    let dir = temp_dir("synth");
    let (a, b, c) = (dir.join("a"), dir.join("b"), dir.join("c"));
    let run = |out: &Path, seed: &str| {
        ok_stdout(&storm(&[
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--images",
            "6",
            "--seed",
            seed,
            "--size",
            "96",
        ]))
    };
    let text = run(&a, "3");
    // "wrote DIR: 6 images, N objects (P polygons, R RLE)"
    let nums: Vec<usize> = text
        .split(|ch: char| !ch.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    let n = nums.len();
    let (images, objects, polygons, rles) = (nums[n - 4], nums[n - 3], nums[n - 2], nums[n - 1]);
    assert_eq!(images, 6);
    assert_eq!(polygons + rles, objects);
    assert!(polygons > 0 && rles > 0, "{text}");

    let ds = CocoDataset::open_root(&a, None).unwrap();
    assert_eq!(ds.len(), 6);
    assert_eq!(ds.annotations().len(), objects);
    assert_eq!(ds.categories().len(), 15);
    assert_eq!(ds.category_name(1), Some("red cube"));
    let palette = storm::data::synth::COLOURS;
    for i in 0..ds.len() {
        let rec = ds.record(i).unwrap();
        assert_eq!((rec.image.height, rec.image.width), (96, 96));
        assert!(
            (1..=5).contains(&rec.masks.len()),
            "image {i}: {} objects",
            rec.masks.len()
        );
        for (m, name) in rec.masks.iter().zip(&rec.names) {
            assert!(m.area() > 20, "image {i}: {name} has {} pixels", m.area());
            // The object's pixels carry its category's colour: the mean colour's direction is
            // nearest to that colour's among the five.
            let mut mean = [0f64; 3];
            for p in 0..96 * 96 {
                if m.data[p] != 0 {
                    for (c, v) in mean.iter_mut().enumerate() {
                        *v += rec.image.data[p * 3 + c] as f64;
                    }
                }
            }
            let cos = |a: [f64; 3], b: [u8; 3]| {
                let b = b.map(|v| v as f64);
                let dot: f64 = (0..3).map(|c| a[c] * b[c]).sum();
                dot / (a.iter().map(|v| v * v).sum::<f64>().sqrt()
                    * b.iter().map(|v| v * v).sum::<f64>().sqrt())
            };
            let best = palette
                .iter()
                .max_by(|x, y| cos(mean, x.1).partial_cmp(&cos(mean, y.1)).unwrap())
                .unwrap();
            assert!(
                name.starts_with(best.0),
                "image {i}: {name} looks {}",
                best.0
            );
        }
        // Visible masks do not overlap.
        for p in 0..96 * 96 {
            assert!(rec.masks.iter().map(|m| m.data[p] as u32).sum::<u32>() <= 1);
        }
    }

    // Same seed: byte-identical output; another seed: different scenes.
    run(&b, "3");
    run(&c, "4");
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_eq!(read(&a, "instances.json"), read(&b, "instances.json"));
    assert_eq!(
        read(&a, "images/000000000005.png"),
        read(&b, "images/000000000005.png")
    );
    assert_ne!(
        read(&a, "images/000000000000.png"),
        read(&c, "images/000000000000.png")
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------- storm data inspect

fn load_dump(path: &Path) -> HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu).unwrap()
}

#[test]
fn inspect_dump_of_coco_equals_pycocotools() {
    let dir = temp_dir("dump-coco");
    let out = dir.join("masks.safetensors");
    let root = fixture("coco-mini");
    let text = ok_stdout(&storm(&[
        "data",
        "inspect",
        "--format",
        "coco",
        "--root",
        root.to_str().unwrap(),
        "--dump",
        out.to_str().unwrap(),
    ]));
    assert!(text.contains("images: 8\n"), "{text}");
    assert!(text.contains("objects: 20\n"), "{text}");
    assert!(text.contains("images without objects: 1\n"), "{text}");
    assert!(text.contains("images with ignore regions: 2\n"), "{text}");
    assert!(text.contains("red ball"), "{text}");
    let dump = load_dump(&out);
    let golden = read_npz(&fixture("coco-mini/decoded-masks.npz"));
    assert_eq!(dump.len(), golden.len());
    for (name, g) in &golden {
        let t = &dump[name];
        assert_eq!(t.dtype(), candle_core::DType::U8);
        assert_eq!(t.dims(), g.shape.as_slice(), "{name}");
        assert_eq!(
            t.flatten_all().unwrap().to_vec1::<u8>().unwrap(),
            g.as_u8().unwrap(),
            "{name}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn inspect_dump_of_vgcoco_and_voc_names_masks_by_image_and_index() {
    let dir = temp_dir("dump-vg");
    for (format, root, count, first, area) in [
        (
            "vgcoco",
            fixture("vgcoco-mini/shard-000000.tar"),
            24,
            "1000_1",
            1035,
        ),
        ("voc", fixture("voc-mini"), 10, "2012_000000_1", 501),
    ] {
        let out = dir.join(format!("{format}.safetensors"));
        let text = ok_stdout(&storm(&[
            "data",
            "inspect",
            "--format",
            format,
            "--root",
            root.to_str().unwrap(),
            "--dump",
            out.to_str().unwrap(),
        ]));
        assert!(text.contains(&format!("objects: {count}\n")), "{text}");
        let dump = load_dump(&out);
        assert_eq!(dump.len(), count);
        let t = &dump[first];
        let sum: u32 = t
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap()
            .iter()
            .map(|&v| v as u32)
            .sum();
        assert_eq!(sum as usize, area, "{format} {first}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------- errors

#[test]
fn missing_and_malformed_annotation_files_are_named() {
    let dir = temp_dir("errors");
    let missing = dir.join("nope/instances.json");
    let err = CocoDataset::open(&missing, &dir).unwrap_err();
    assert!(matches!(err, DataError::Io { .. }));
    assert!(
        err.to_string().contains(&missing.display().to_string()),
        "{err}"
    );

    let bad = dir.join("bad.json");
    std::fs::write(&bad, b"{\"images\": [ {\"id\": 1,").unwrap();
    let err = CocoDataset::open(&bad, &dir).unwrap_err();
    assert!(matches!(err, DataError::Json { .. }), "{err}");
    assert!(err.to_string().contains("bad.json"), "{err}");

    // An annotation pointing at an unknown image is named with its id.
    let orphan = dir.join("orphan.json");
    std::fs::write(
        &orphan,
        br#"{"images": [], "categories": [{"id": 1, "name": "x"}],
            "annotations": [{"id": 77, "image_id": 5, "category_id": 1, "segmentation": [[0,0,1,0,1,1]]}]}"#,
    )
    .unwrap();
    let msg = CocoDataset::open(&orphan, &dir).unwrap_err().to_string();
    assert!(
        msg.contains("orphan.json") && msg.contains("annotation 77") && msg.contains("image_id 5"),
        "{msg}"
    );

    // The binary prints the file in its error and exits non-zero.
    let out = storm(&[
        "data",
        "inspect",
        "--format",
        "coco",
        "--root",
        dir.to_str().unwrap(),
        "--ann",
        missing.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains(&missing.display().to_string()), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn coco_root_in_the_official_layout_is_found() {
    // ROOT/annotations/instances_val2017.json with images in ROOT/val2017/, as COCO ships.
    let dir = temp_dir("official");
    std::fs::create_dir_all(dir.join("annotations")).unwrap();
    std::fs::create_dir_all(dir.join("val2017")).unwrap();
    std::fs::copy(
        fixture("coco-mini/instances.json"),
        dir.join("annotations/instances_val2017.json"),
    )
    .unwrap();
    for e in std::fs::read_dir(fixture("coco-mini/images")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.join("val2017").join(p.file_name().unwrap())).unwrap();
    }
    let ds = CocoDataset::open_root(&dir, None).unwrap();
    assert_eq!(ds.image_dir(), dir.join("val2017"));
    assert_eq!(ds.record(1).unwrap().masks.len(), 5);

    // Two candidate annotation files: the error lists them instead of guessing.
    std::fs::copy(
        fixture("coco-mini/instances.json"),
        dir.join("annotations/instances_train2017.json"),
    )
    .unwrap();
    let msg = CocoDataset::open_root(&dir, None).unwrap_err().to_string();
    assert!(
        msg.contains("instances_train2017.json") && msg.contains("--ann"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
