//! Throughput of the object-discovery metric engine at the paper's evaluation size: soft masks on a
//! 16×16 patch grid (DINOv2-B/14 at 224), K = 7 slots, GT at 320×320 (the center-crop protocol,
//! docs/stage1.md#resolution), 10 instance channels with 3–8 objects, VOC-like void borders on a
//! third of the images. Times `MetricAccumulator::update` (upsampling, argmax, targets, FG-ARI,
//! mBO^i, mBO^c, CorLoc) over the whole set.
//!
//! `cargo bench --bench metrics` (release profile), optionally followed by
//! `-- --images N --size S --slots K --grid G --threads T --chunk B`.

use std::time::Instant;

use storm::eval::{GtMasks, MetricAccumulator, MetricConfig, SoftMasks};

struct Opts {
    images: usize,
    size: usize,
    slots: usize,
    grid: usize,
    channels: usize,
    chunk: usize,
    threads: Vec<usize>,
}

fn opts() -> Opts {
    let mut o = Opts {
        images: 5000,
        size: 320,
        slots: 7,
        grid: 16,
        channels: 10,
        chunk: 100,
        threads: vec![1, 0],
    };
    let args: Vec<String> = std::env::args().collect();
    let mut i = 1;
    while i < args.len() {
        let val = || args.get(i + 1).cloned().unwrap_or_default();
        let num = |s: String| {
            s.parse::<usize>()
                .unwrap_or_else(|_| panic!("bad value `{s}` for {}", args[i]))
        };
        match args[i].as_str() {
            "--images" => o.images = num(val()),
            "--size" => o.size = num(val()),
            "--slots" => o.slots = num(val()),
            "--grid" => o.grid = num(val()),
            "--chunk" => o.chunk = num(val()),
            "--threads" => o.threads = val().split(',').map(|s| num(s.to_string())).collect(),
            _ => {
                // `cargo bench` passes `--bench`; ignore anything else that is not ours.
                i += 1;
                continue;
            }
        }
        i += 2;
    }
    o
}

/// A small deterministic generator, so every run scores the same data.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn below(&mut self, n: usize) -> usize {
        ((self.next() * n as f32) as usize).min(n - 1)
    }
}

struct Chunk {
    pred: Vec<f32>,
    inst: Vec<u8>,
    classes: Vec<i64>,
    ignore: Vec<u8>,
}

fn make_chunk(o: &Opts, rng: &mut Lcg) -> Chunk {
    let (b, k, g, s, c) = (o.chunk, o.slots, o.grid, o.size, o.channels);
    let mut pred = vec![0f32; b * k * g * g];
    for img in pred.chunks_exact_mut(k * g * g) {
        // Softmax over slots of random logits, as the decoder's alpha masks are.
        for p in 0..g * g {
            let logits: Vec<f32> = (0..k).map(|_| 4.0 * rng.next()).collect();
            let m = logits.iter().cloned().fold(f32::MIN, f32::max);
            let e: Vec<f32> = logits.iter().map(|l| (l - m).exp()).collect();
            let z: f32 = e.iter().sum();
            for (j, v) in e.iter().enumerate() {
                img[j * g * g + p] = v / z;
            }
        }
    }
    let mut inst = vec![0u8; b * c * s * s];
    let mut classes = vec![0i64; b * c];
    let mut ignore = vec![0u8; b * s * s];
    for i in 0..b {
        let n = 3 + rng.below(6);
        for ch in 0..n {
            classes[i * c + ch] = 1 + rng.below(90) as i64;
            // An axis-aligned ellipse; neighbours overlap now and then, as COCO instances do.
            let (cy, cx) = (rng.next() * s as f32, rng.next() * s as f32);
            let (ry, rx) = (
                8.0 + rng.next() * s as f32 / 4.0,
                8.0 + rng.next() * s as f32 / 4.0,
            );
            let m = &mut inst[(i * c + ch) * s * s..(i * c + ch + 1) * s * s];
            for y in 0..s {
                let dy = (y as f32 - cy) / ry;
                for x in 0..s {
                    let dx = (x as f32 - cx) / rx;
                    m[y * s + x] = (dx * dx + dy * dy <= 1.0) as u8;
                }
            }
        }
        if i % 3 == 0 {
            let v = &mut ignore[i * s * s..(i + 1) * s * s];
            for y in 0..s {
                for x in 0..s {
                    v[y * s + x] = (x < 3 || y < 3 || x >= s - 3 || y >= s - 3) as u8;
                }
            }
        }
    }
    Chunk {
        pred,
        inst,
        classes,
        ignore,
    }
}

/// CPU seconds this process has used (user + system), from `/proc/self/stat` on Linux: on a
/// shared machine the wall time depends on the other tenants, the CPU time much less.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on every mainstream Linux build
}

fn main() {
    let o = opts();
    let mut rng = Lcg(7);
    // A few distinct chunks, cycled, keep memory small for any --images.
    let chunks: Vec<Chunk> = (0..4).map(|_| make_chunk(&o, &mut rng)).collect();
    let (b, k, g, s, c) = (o.chunk, o.slots, o.grid, o.size, o.channels);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "metrics: {} images, GT {s}x{s}, K = {k}, grid {g}x{g}, {c} GT channels, chunk {b}, {cores} cores",
        o.images
    );
    println!("| threads | wall s | CPU s | images/s (wall) | FG-ARI | mBO^i | mBO^c |");
    println!("|---|---|---|---|---|---|---|");
    for &t in &o.threads {
        let mut acc = MetricAccumulator::new(MetricConfig {
            threads: t,
            ..MetricConfig::default()
        });
        let start = Instant::now();
        let cpu0 = cpu_seconds();
        let mut done = 0;
        let mut i = 0;
        while done < o.images {
            let ch = &chunks[i % chunks.len()];
            let n = b.min(o.images - done);
            let p = SoftMasks::new("pred_masks", &ch.pred[..n * k * g * g], &[n, k, g, g]).unwrap();
            let gt = GtMasks::new(
                &ch.inst[..n * c * s * s],
                &[n, c, s, s],
                &ch.classes[..n * c],
                &[n, c],
                Some((&ch.ignore[..n * s * s], &[n, 1, s, s])),
            )
            .unwrap();
            acc.update(&p, &gt).unwrap();
            done += n;
            i += 1;
        }
        let secs = start.elapsed().as_secs_f64();
        let cpu = match (cpu0, cpu_seconds()) {
            (Some(a), Some(b)) => format!("{:.2}", b - a),
            _ => "n/a".into(),
        };
        let sum = acc.summary();
        let threads = if t == 0 { cores } else { t };
        println!(
            "| {threads} | {secs:.2} | {cpu} | {:.0} | {:.4} | {:.4} | {:.4} |",
            o.images as f64 / secs,
            sum.fg_ari.unwrap_or(f64::NAN),
            sum.mbo_instance.unwrap_or(f64::NAN),
            sum.mbo_class.unwrap_or(f64::NAN)
        );
    }
}
