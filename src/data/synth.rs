//! Procedural multi-object scenes in COCO layout (`storm synth`): toy cubes, balls and cylinders in
//! five colours on a smooth background, with categories such as "red cube", for the quickstart and the
//! CPU training tests.
//!
//! Output: `DIR/images/<000000000000>.png` and `DIR/instances.json`, which [`super::coco`] reads
//! with `CocoDataset::open_root(DIR, None)`. Masks are the *visible* parts (later objects occlude
//! earlier ones, as COCO annotates). An unoccluded cube is stored as a polygon, everything else as
//! compressed RLE, so both segmentation kinds are exercised; a cube's pixels are painted from the
//! polygon's own pycocotools rasterisation, so image and annotation agree exactly.
//!
//! Everything is a function of `seed`: image `i` uses ChaCha8 stream `i` of that seed, so the first
//! `N` images are the same whatever `--images` is.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use super::image::{save_png, RgbImage};
use super::rle;
use super::{DataError, Mask};

pub const COLOURS: [(&str, [u8; 3]); 5] = [
    ("red", [210, 45, 40]),
    ("green", [45, 165, 65]),
    ("blue", [45, 85, 215]),
    ("yellow", [230, 200, 35]),
    ("purple", [145, 60, 185]),
];
pub const SHAPES: [&str; 3] = ["cube", "ball", "cylinder"];

/// COCO category id of a colour and shape: 1-based, colour-major ("red cube" = 1, "red ball" = 2, …).
pub fn category_id(colour: usize, shape: usize) -> u64 {
    (colour * SHAPES.len() + shape + 1) as u64
}

pub fn category_name(colour: usize, shape: usize) -> String {
    format!("{} {}", COLOURS[colour].0, SHAPES[shape])
}

#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    pub images: usize,
    pub seed: u64,
    /// Square image side in pixels.
    pub size: usize,
    pub min_objects: usize,
    pub max_objects: usize,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            images: 100,
            seed: 0,
            size: 224,
            min_objects: 2,
            max_objects: 5,
        }
    }
}

/// What a run wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SynthSummary {
    pub images: usize,
    pub objects: usize,
    pub polygons: usize,
    pub rles: usize,
}

/// One placed object before occlusion.
struct Object {
    colour: usize,
    shape: usize,
    full: Vec<u8>,
    polygon: Option<Vec<f64>>,
}

/// Minimum share of an object's own area that must stay visible when later objects are placed.
const MIN_VISIBLE: f64 = 0.6;
/// Placement attempts per object before the scene keeps the objects it has.
const TRIES: usize = 50;

/// Generate `cfg.images` scenes and write them under `out` (atomically, file by file, the JSON last),
/// calling `on_image` after each image.
pub fn write_coco(
    out: &Path,
    cfg: &SynthConfig,
    mut on_image: impl FnMut(),
) -> Result<SynthSummary, DataError> {
    if cfg.min_objects == 0 || cfg.min_objects > cfg.max_objects {
        return Err(DataError::invalid(
            out,
            format!(
                "objects per image must satisfy 1 <= min ({}) <= max ({})",
                cfg.min_objects, cfg.max_objects
            ),
        ));
    }
    if cfg.size < 32 {
        return Err(DataError::invalid(
            out,
            format!("image size {} is below 32 pixels", cfg.size),
        ));
    }
    let n = cfg.size;
    let mut summary = SynthSummary::default();
    let mut images = Vec::new();
    let mut annotations = Vec::new();
    for i in 0..cfg.images {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(i as u64);
        let (img, objects) = scene(&mut rng, cfg);
        let file_name = format!("{i:012}.png");
        save_png(&out.join("images").join(&file_name), &img)?;
        let image_id = (i + 1) as u64;
        images.push(json!({"id": image_id, "file_name": file_name, "height": n, "width": n}));
        for (obj, visible) in objects {
            let area = visible.area();
            let bbox = bbox_of(&visible);
            let unoccluded = visible.data == obj.full;
            let segmentation = match (&obj.polygon, unoccluded) {
                (Some(p), true) => {
                    summary.polygons += 1;
                    json!([p])
                }
                _ => {
                    summary.rles += 1;
                    let r = rle::encode(n, n, &visible.data);
                    json!({"size": [n, n], "counts": rle::counts_to_string(&r.counts)})
                }
            };
            summary.objects += 1;
            annotations.push(json!({
                "id": summary.objects as u64,
                "image_id": image_id,
                "category_id": category_id(obj.colour, obj.shape),
                "segmentation": segmentation,
                "area": area as f64,
                "bbox": bbox,
                "iscrowd": 0,
            }));
        }
        summary.images += 1;
        on_image();
    }
    let categories: Vec<_> = (0..COLOURS.len())
        .flat_map(|c| (0..SHAPES.len()).map(move |s| (c, s)))
        .map(|(c, s)| json!({"id": category_id(c, s), "name": category_name(c, s), "supercategory": "toy"}))
        .collect();
    let doc = json!({
        "info": {"description": format!("storm synth: {} images, seed {}", cfg.images, cfg.seed)},
        "images": images,
        "annotations": annotations,
        "categories": categories,
    });
    let path = out.join("instances.json");
    let bytes = serde_json::to_vec(&doc).expect("JSON values serialise");
    crate::util::fs::atomic_write(&path, &bytes)
        .map_err(|source| DataError::Write { path, source })?;
    Ok(summary)
}

/// `[x, y, w, h]` of the set pixels, COCO style (pixel edges).
fn bbox_of(m: &Mask) -> [f64; 4] {
    let (mut x0, mut y0, mut x1, mut y1) = (m.width, m.height, 0, 0);
    for y in 0..m.height {
        for x in 0..m.width {
            if m.get(y, x) != 0 {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x + 1);
                y1 = y1.max(y + 1);
            }
        }
    }
    if x1 == 0 {
        return [0.0; 4];
    }
    [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64]
}

/// One scene: the image and, per object in painting order, the object and its visible mask.
fn scene(rng: &mut ChaCha8Rng, cfg: &SynthConfig) -> (RgbImage, Vec<(Object, Mask)>) {
    let n = cfg.size;
    let mut img = background(rng, n);
    let target = rng.random_range(cfg.min_objects..=cfg.max_objects);
    let mut objects: Vec<Object> = Vec::new();
    let mut visible: Vec<Vec<u8>> = Vec::new();
    for _ in 0..target {
        let mut placed = false;
        for _ in 0..TRIES {
            let cand = random_object(rng, n);
            // Reject a placement that would hide too much of an earlier object.
            let ok = objects.iter().zip(&visible).all(|(o, vis)| {
                let full: usize = o.full.iter().map(|&v| v as usize).sum();
                let left: usize = vis
                    .iter()
                    .zip(&cand.full)
                    .map(|(&v, &c)| (v & !c & 1) as usize)
                    .sum();
                left as f64 >= MIN_VISIBLE * full as f64
            });
            if ok {
                for vis in visible.iter_mut() {
                    for (v, &c) in vis.iter_mut().zip(&cand.full) {
                        *v &= !c & 1;
                    }
                }
                visible.push(cand.full.clone());
                objects.push(cand);
                placed = true;
                break;
            }
        }
        if !placed {
            break;
        }
    }
    for o in &objects {
        paint(&mut img, o, rng);
    }
    let out = objects
        .into_iter()
        .zip(visible)
        .map(|(o, v)| {
            (
                o,
                Mask {
                    height: n,
                    width: n,
                    data: v,
                },
            )
        })
        .collect();
    (img, out)
}

/// A light, low-saturation vertical gradient: a table top under soft light.
fn background(rng: &mut ChaCha8Rng, n: usize) -> RgbImage {
    let top: [f32; 3] = std::array::from_fn(|_| rng.random_range(170.0..235.0));
    let bottom: [f32; 3] =
        std::array::from_fn(|c| (top[c] - rng.random_range(15.0..45.0)).max(0.0));
    let mut data = Vec::with_capacity(n * n * 3);
    for y in 0..n {
        let t = y as f32 / (n - 1) as f32;
        for _ in 0..n {
            for c in 0..3 {
                data.push((top[c] * (1.0 - t) + bottom[c] * t).round() as u8);
            }
        }
    }
    RgbImage {
        width: n,
        height: n,
        data,
    }
}

fn random_object(rng: &mut ChaCha8Rng, n: usize) -> Object {
    let colour = rng.random_range(0..COLOURS.len());
    let shape = rng.random_range(0..SHAPES.len());
    let nf = n as f64;
    let s = rng.random_range(nf / 7.0..nf / 3.5);
    let margin = s * 0.75 + 1.0;
    let cx = rng.random_range(margin..nf - margin);
    let cy = rng.random_range(margin..nf - margin);
    let (full, polygon) = match SHAPES[shape] {
        "cube" => {
            let theta = rng.random_range(0.0..std::f64::consts::FRAC_PI_2);
            let half = s / 2.0;
            let mut poly = Vec::with_capacity(8);
            for k in 0..4 {
                let a =
                    theta + k as f64 * std::f64::consts::FRAC_PI_2 + std::f64::consts::FRAC_PI_4;
                // Rounded to hundredths so the polygon written to JSON is the one rasterised.
                let r = half * std::f64::consts::SQRT_2;
                poly.push(((cx + r * a.cos()) * 100.0).round() / 100.0);
                poly.push(((cy + r * a.sin()) * 100.0).round() / 100.0);
            }
            let m = rle::decode(&rle::from_polygon(&poly, n, n))
                .expect("rasterised polygons cover the image");
            (m, Some(poly))
        }
        "ball" => {
            let r = s / 2.0;
            (
                pixels(n, |x, y| (x - cx).powi(2) + (y - cy).powi(2) <= r * r),
                None,
            )
        }
        _ => {
            // Upright cylinder: a body between two elliptic caps.
            let (hw, hh) = (s * 0.35, s / 2.0);
            let e = hw * 0.4;
            let in_ellipse =
                |x: f64, y: f64, ey: f64| ((x - cx) / hw).powi(2) + ((y - ey) / e).powi(2) <= 1.0;
            (
                pixels(n, |x, y| {
                    ((x - cx).abs() <= hw && (y - cy).abs() <= hh - e)
                        || in_ellipse(x, y, cy - hh + e)
                        || in_ellipse(x, y, cy + hh - e)
                }),
                None,
            )
        }
    };
    Object {
        colour,
        shape,
        full,
        polygon,
    }
}

/// Row-major mask of the pixels whose centres satisfy `inside`.
fn pixels(n: usize, inside: impl Fn(f64, f64) -> bool) -> Vec<u8> {
    let mut m = vec![0u8; n * n];
    for y in 0..n {
        for x in 0..n {
            m[y * n + x] = inside(x as f64 + 0.5, y as f64 + 0.5) as u8;
        }
    }
    m
}

/// Paint an object's full mask (later objects paint over it) with simple shading: a light from the
/// top left, so the shapes carry some texture beyond a flat colour.
fn paint(img: &mut RgbImage, o: &Object, rng: &mut ChaCha8Rng) {
    let n = img.width;
    let base: [f32; 3] =
        std::array::from_fn(|c| COLOURS[o.colour].1[c] as f32 + rng.random_range(-15.0..15.0));
    let (mut x0, mut y0, mut x1, mut y1) = (n, n, 0, 0);
    for y in 0..n {
        for x in 0..n {
            if o.full[y * n + x] != 0 {
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
        }
    }
    let (cx, cy) = ((x0 + x1) as f32 / 2.0, (y0 + y1) as f32 / 2.0);
    let r = ((x1 - x0).max(y1 - y0) as f32 / 2.0).max(1.0);
    for y in y0..=y1 {
        for x in x0..=x1 {
            if o.full[y * n + x] == 0 {
                continue;
            }
            let (dx, dy) = ((x as f32 - cx) / r, (y as f32 - cy) / r);
            let shade = match SHAPES[o.shape] {
                // Radial falloff from a highlight up and to the left.
                "ball" => 1.25 - 0.45 * ((dx + 0.35).powi(2) + (dy + 0.35).powi(2)).sqrt(),
                // Lit from the left, brighter on the top cap.
                "cylinder" => 1.1 - 0.3 * dx - if dy < -0.55 { -0.15 } else { 0.0 },
                _ => 1.05 - 0.15 * (dx + dy),
            };
            let px = &mut img.data[(y * n + x) * 3..][..3];
            for (v, b) in px.iter_mut().zip(base) {
                *v = (b * shade).clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_a_function_of_seed_and_index() {
        let cfg = SynthConfig {
            images: 1,
            seed: 7,
            size: 64,
            min_objects: 2,
            max_objects: 4,
        };
        let gen = |seed: u64, i: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(i);
            let (img, objs) = scene(&mut rng, &cfg);
            (
                img,
                objs.into_iter()
                    .map(|(o, m)| (o.colour, o.shape, m))
                    .collect::<Vec<_>>(),
            )
        };
        assert_eq!(gen(7, 3), gen(7, 3));
        assert_ne!(gen(7, 3).0, gen(7, 4).0);
        assert_ne!(gen(7, 3).0, gen(8, 3).0);
    }

    #[test]
    fn visible_masks_are_disjoint_and_mostly_visible() {
        let cfg = SynthConfig {
            images: 1,
            seed: 1,
            size: 96,
            min_objects: 4,
            max_objects: 6,
        };
        for i in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
            rng.set_stream(i);
            let (_, objs) = scene(&mut rng, &cfg);
            assert!(!objs.is_empty());
            let mut cover = vec![0u8; 96 * 96];
            for (o, m) in &objs {
                let full: usize = o.full.iter().map(|&v| v as usize).sum();
                assert!(m.area() as f64 >= MIN_VISIBLE * full as f64, "scene {i}");
                for (c, &v) in cover.iter_mut().zip(&m.data) {
                    *c += v;
                }
            }
            assert!(
                cover.iter().all(|&c| c <= 1),
                "scene {i}: visible masks overlap"
            );
        }
    }
}
