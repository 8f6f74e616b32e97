//! Property tests of the parsers storm wrote itself (issue 21): whatever the bytes, they answer
//! with a value or an error, never a panic; where storm also writes the format, what it writes
//! reads back as it was. Cases are drawn from a seeded ChaCha generator (the crate's own `rand`,
//! so no test-only dependency changes the build's feature set and rebuilds candle); a failing case
//! is reported with its index, and the same seed replays it. Case counts are kept small so the
//! file runs in seconds.

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use storm::data::{npy, rle};

/// Run `check` on `n` cases drawn from a generator seeded by the test's name; a panic names the
/// case.
fn cases(name: &str, n: usize, mut check: impl FnMut(&mut ChaCha8Rng)) {
    let seed = storm::util::hash::fnv1a(name.as_bytes(), storm::util::hash::FNV_OFFSET);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for case in 0..n {
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| check(&mut rng)));
        if let Err(e) = result {
            panic!("{name}: case {case} of {n} (seed {seed:#x}) failed: {e:?}");
        }
    }
}

fn bytes(rng: &mut ChaCha8Rng, max: usize) -> Vec<u8> {
    let n = rng.random_range(0..=max);
    (0..n).map(|_| rng.random()).collect()
}

/// A `.npy` v1 buffer of little-endian f32 values in C order, as numpy writes it.
fn npy_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_txt}, }}");
    // numpy pads the header with spaces to a multiple of 64 bytes, newline last.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

#[test]
fn rle_round_trips_any_mask() {
    cases("rle-round-trip", 256, |rng| {
        let (h, w) = (rng.random_range(1..12usize), rng.random_range(1..12usize));
        let p: f64 = rng.random();
        let mask: Vec<u8> = (0..h * w).map(|_| rng.random_bool(p) as u8).collect();
        let r = rle::encode(h, w, &mask);
        assert_eq!(rle::decode(&r).unwrap(), mask);
        let text = rle::counts_to_string(&r.counts);
        assert_eq!(rle::counts_from_string(&text).unwrap(), r.counts);
    });
}

#[test]
fn rle_strings_and_counts_never_panic() {
    cases("rle-arbitrary", 512, |rng| {
        // Mostly the alphabet of compressed counts ('0'..='o'), sometimes anything.
        let n = rng.random_range(0..40);
        let text: String = (0..n)
            .map(|_| {
                if rng.random_bool(0.9) {
                    rng.random_range(b'0'..=b'o') as char
                } else {
                    rng.random::<char>()
                }
            })
            .collect();
        let _ = rle::counts_from_string(&text);
        let (h, w) = (rng.random_range(0..10usize), rng.random_range(0..10usize));
        let k = rng.random_range(0..12);
        let counts: Vec<u32> = (0..k).map(|_| rng.random_range(0..200)).collect();
        let r = rle::Rle {
            height: h,
            width: w,
            counts,
        };
        if let Ok(m) = rle::decode(&r) {
            assert_eq!(m.len(), h * w);
        }
    });
}

#[test]
fn coco_polygons_never_panic_and_fill_the_image_size() {
    cases("coco-polygons", 256, |rng| {
        let (h, w) = (rng.random_range(1..24usize), rng.random_range(1..24usize));
        let polys: Vec<Vec<f64>> = (0..rng.random_range(0..4))
            .map(|_| {
                (0..rng.random_range(0..12))
                    .map(|_| rng.random_range(-50.0..80.0))
                    .collect()
            })
            .collect();
        match rle::polygons_to_mask(&polys, h, w) {
            Ok(m) => {
                assert_eq!(m.len(), h * w);
                assert!(m.iter().all(|&v| v <= 1));
            }
            Err(e) => assert!(matches!(e, rle::RleError::MixedBoxes { .. }), "{e}"),
        }
    });
}

#[test]
fn npy_round_trips_and_arbitrary_bytes_never_panic() {
    cases("npy", 256, |rng| {
        let dims: Vec<usize> = (0..rng.random_range(1..4))
            .map(|_| rng.random_range(1..5))
            .collect();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = (0..n).map(|_| rng.random_range(-1e3..1e3)).collect();
        let good = npy_f32(&dims, &values);
        let a = npy::parse(&good).unwrap();
        assert_eq!(a.shape, dims);
        assert_eq!(a.to_f32(), values);
        // Cut short, a flipped byte, noise after a valid start, pure noise: a value or an error.
        let cut = rng.random_range(0..=good.len());
        let _ = npy::parse(&good[..cut]);
        let mut flipped = good.clone();
        let i = rng.random_range(0..flipped.len());
        flipped[i] ^= rng.random_range(1..=255u8);
        let _ = npy::parse(&flipped);
        let mut noisy = good[..cut].to_vec();
        noisy.extend(bytes(rng, 200));
        let _ = npy::parse(&noisy);
        let _ = npy::parse(&bytes(rng, 300));
    });
}

#[test]
fn onnx_protobuf_reader_never_panics() {
    cases("onnx", 512, |rng| {
        let noise = bytes(rng, 300);
        let _ = storm::backbones::onnx::parse(&noise);
    });
}

#[test]
fn webdataset_tar_reader_never_panics_on_damaged_shards() {
    let good = std::fs::read(common::fixture("vgcoco-mini/shard-000000.tar")).unwrap();
    let dir = common::tmp_dir("prop-tar");
    let p = dir.join("shard.tar");
    cases("webdataset-tar", 48, |rng| {
        let mut b = good[..rng.random_range(0..=good.len())].to_vec();
        for _ in 0..rng.random_range(0..6) {
            if !b.is_empty() {
                let i = rng.random_range(0..b.len());
                b[i] ^= rng.random_range(1..=255u8);
            }
        }
        std::fs::write(&p, &b).unwrap();
        let _ = storm::data::vgcoco::index_tar(&p);
        if let Ok(ds) = storm::data::vgcoco::VgCocoDataset::open(&p) {
            for i in 0..ds.len() {
                let _ = ds.record(i);
            }
        }
    });
}

#[test]
fn episode_header_reader_never_panics() {
    let dir = common::tmp_dir("prop-episode");
    let p = dir.join("episode_000000.safetensors");
    const ALPHABET: &[u8] = b"abc{}:\",[]0123";
    cases("episode-header", 128, |rng| {
        // A header-length prefix (sometimes larger than the file), then noise or near-JSON.
        let header = if rng.random_bool(0.5) {
            bytes(rng, 300)
        } else {
            let inner: String = (0..rng.random_range(0..30))
                .map(|_| ALPHABET[rng.random_range(0..ALPHABET.len())] as char)
                .collect();
            format!("{{\"__metadata__\":{{\"storm\":\"{inner}\"}}}}").into_bytes()
        };
        let len = if rng.random_bool(0.8) {
            header.len() as u64
        } else {
            rng.random_range(0..1000)
        };
        let mut b = len.to_le_bytes().to_vec();
        b.extend_from_slice(&header);
        std::fs::write(&p, &b).unwrap();
        let _ = storm::data::episodes::read_episode_meta(&p);
        let _ = storm::data::episodes::read_mask_entities(&p);
    });
}
