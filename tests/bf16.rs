//! The bf16 matmul (`precision = "bf16"`): the op against the f32 composite on rounded operands
//! (shapes, broadcasting, transposed and strided views, backward), the error it makes against
//! plain f32, the backbones' features on the fixtures, and stage 1's loss curve against the f32
//! run. Everything but `precision_is_recorded_or_falls_back_with_a_reason` needs the `mkl`
//! build (`cargo test --features mkl --test bf16`); on a CPU without AMX-BF16 / AVX-512-BF16 it
//! runs on MKL's emulation of them (`STORM_FORCE_BF16`), which computes the same values.
//!
//! Tolerances (relative Frobenius error, ‖x − y‖ / ‖y‖):
//! - op vs f32 on the same bf16-rounded operands: 1e-5 (f32 summation order only);
//! - op vs f32 on the raw operands, forward and both gradients: 1e-2 (bf16 keeps 8 mantissa
//!   bits: one rounding is ≤ 2⁻⁹ relative, ~3·10⁻³ for a product of two rounded operands);
//! - backbone patch features (every linear and attention product in bf16): 1e-2 (measured
//!   2.4e-3 for dinov2-tiny, 3.1e-3 for clip-tiny);
//! - stage 1: l_rec averaged over windows of 50 steps within 10 % of the f32 run, and the final
//!   window within 10 % too.

#![cfg_attr(not(feature = "mkl"), allow(dead_code, unused_imports))]

mod common;

use candle_core::{DType, Device, Tensor, Var};
use common::{fixture, tmp_dir};
use storm::nn::precision::{self, Autocast};
use storm::nn::{matmul, Precision};

fn rel(got: &Tensor, want: &Tensor) -> f32 {
    let d = (got - want).unwrap().sqr().unwrap().sum_all().unwrap();
    let n = want.sqr().unwrap().sum_all().unwrap();
    (d.to_scalar::<f32>().unwrap() / n.to_scalar::<f32>().unwrap()).sqrt()
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    let mut r = storm::util::rng::Rng::new(seed);
    let n: usize = shape.iter().product();
    Tensor::from_vec(r.normal_vec(n, 0.0, 1.0), shape, &Device::Cpu).unwrap()
}

/// What a bf16×bf16→f32 gemm computes: the f32 product of the rounded operands.
fn composite(a: &Tensor, b: &Tensor) -> Tensor {
    let _f32 = Autocast::new(Precision::F32);
    let r = storm::nn::matmul::round_to_bf16;
    matmul(&r(a).unwrap(), &r(b).unwrap()).unwrap()
}

/// Whether the bf16 path can run here. On a CPU without AMX-BF16 / AVX-512-BF16 the tests set
/// `STORM_FORCE_BF16` (MKL emulates the instructions: the same results, slower), so they check
/// the op everywhere the `mkl` build runs; only a build without MKL skips.
fn bf16_available() -> bool {
    // Every test of this file sets the same value before its first precision call, so the
    // once-per-process decision is the same whichever test makes it.
    std::env::set_var(precision::FORCE_BF16_ENV, "1");
    match precision::bf16_unavailable() {
        None => true,
        Some(why) => {
            common::skip("STORM_REQUIRE_BF16", &format!("bf16 cannot run: {why}"));
            false
        }
    }
}

/// Shapes `(a, b)` covering the op's cases: one 2-D gemm, a rank-2 right operand folded under a
/// 3-D left one (a linear layer), equal batch dims (attention's per-head products), broadcast
/// batch dims on either side, and degenerate rows/columns.
const SHAPES: &[(&[usize], &[usize])] = &[
    (&[37, 50], &[50, 29]),
    (&[2, 9, 33], &[33, 17]),
    (&[2, 3, 16, 24], &[2, 3, 24, 20]),
    (&[4, 5, 8], &[1, 8, 6]),
    (&[1, 5, 8], &[3, 8, 6]),
    (&[2, 1, 7, 9], &[1, 3, 9, 4]),
    (&[1, 64], &[64, 1]),
];

#[cfg(feature = "mkl")]
#[test]
fn forward_matches_the_rounded_f32_composite_and_f32() {
    if !bf16_available() {
        return;
    }
    for (i, (sa, sb)) in SHAPES.iter().enumerate() {
        let a = randn(sa, 10 + i as u64);
        let b = randn(sb, 20 + i as u64);
        let got = {
            let _bf16 = Autocast::new(Precision::Bf16);
            matmul(&a, &b).unwrap()
        };
        let want_f32 = {
            let _f32 = Autocast::new(Precision::F32);
            matmul(&a, &b).unwrap()
        };
        assert_eq!(got.dims(), want_f32.dims(), "{sa:?}·{sb:?}");
        let e = rel(&got, &composite(&a, &b));
        assert!(e < 1e-5, "{sa:?}·{sb:?}: vs rounded composite {e}");
        let e = rel(&got, &want_f32);
        assert!(e < 1e-2 && e > 1e-4, "{sa:?}·{sb:?}: vs f32 {e}");
    }
}

/// Transposed operands (MKL transpose flags, no copy) and views that need a gather (a narrowed
/// inner dimension, a permuted batch) give the result of their contiguous copies, up to the
/// summation order of MKL's transposed kernels (relative 1e-6).
#[cfg(feature = "mkl")]
#[test]
fn strided_and_transposed_operands_equal_their_contiguous_copies() {
    if !bf16_available() {
        return;
    }
    let _bf16 = Autocast::new(Precision::Bf16);
    let a = randn(&[3, 20, 12], 1);
    let b = randn(&[3, 16, 12], 2);
    let views: Vec<(Tensor, Tensor)> = vec![
        (a.clone(), b.t().unwrap()),                        // B transposed
        (a.t().unwrap().t().unwrap(), b.t().unwrap()),      // a no-op view pair
        (b.t().unwrap().t().unwrap(), a.t().unwrap()),      // (3,16,12)·(3,12,20)
        (a.narrow(2, 2, 8).unwrap(), randn(&[3, 8, 5], 3)), // row stride 12, 8 columns
        (
            randn(&[12, 3, 20], 4).permute((1, 2, 0)).unwrap(), // fully strided: gathered
            randn(&[12, 7], 5),
        ),
    ];
    for (i, (x, y)) in views.iter().enumerate() {
        let got = matmul(x, y).unwrap();
        let want = matmul(&x.contiguous().unwrap(), &y.contiguous().unwrap()).unwrap();
        assert_eq!(got.dims(), want.dims(), "view {i}");
        let e = rel(&got, &want);
        assert!(e < 1e-6, "view {i}: {e}");
    }
}

/// dA = dC·Bᵀ and dB = Aᵀ·dC through the same bf16 op: equal to the composite's gradients on
/// rounded operands (the upstream gradient rounded too) and close to f32's, broadcast batch
/// dimensions summed back.
#[cfg(feature = "mkl")]
#[test]
fn backward_matches_the_composite_and_f32_with_broadcasting() {
    if !bf16_available() {
        return;
    }
    for (i, (sa, sb)) in SHAPES.iter().enumerate() {
        let a = Var::from_tensor(&randn(sa, 30 + i as u64)).unwrap();
        let b = Var::from_tensor(&randn(sb, 40 + i as u64)).unwrap();
        let grads = |p: Precision| {
            let _g = Autocast::new(p);
            let c = matmul(a.as_tensor(), b.as_tensor()).unwrap();
            let w = randn(c.dims(), 99);
            let g = (c * &w).unwrap().sum_all().unwrap().backward().unwrap();
            (
                g.get(a.as_tensor()).unwrap().clone(),
                g.get(b.as_tensor()).unwrap().clone(),
                w,
            )
        };
        let (ga, gb, w) = grads(Precision::Bf16);
        let (fa, fb, _) = grads(Precision::F32);
        assert_eq!(ga.dims(), a.dims(), "{sa:?}");
        assert_eq!(gb.dims(), b.dims(), "{sb:?}");
        for (g, f, what) in [(&ga, &fa, "dA"), (&gb, &fb, "dB")] {
            let e = rel(g, f);
            assert!(e < 1e-2, "{sa:?}·{sb:?}: {what} vs f32 {e}");
        }
        // The composite: dA = round(W)·round(B)ᵀ, summed over a's broadcast dims.
        let _f32 = Autocast::new(Precision::F32);
        let r = storm::nn::matmul::round_to_bf16;
        let (rw, rb, ra) = (
            r(&w).unwrap(),
            r(b.as_tensor()).unwrap(),
            r(a.as_tensor()).unwrap(),
        );
        let da = matmul(&rw, &rb.t().unwrap()).unwrap();
        let da = sum_to(&da, a.dims());
        let e = rel(&ga, &da);
        assert!(e < 1e-5, "{sa:?}·{sb:?}: dA vs composite {e}");
        let db = matmul(&ra.t().unwrap(), &rw).unwrap();
        let db = sum_to(&db, b.dims());
        let e = rel(&gb, &db);
        assert!(e < 1e-5, "{sa:?}·{sb:?}: dB vs composite {e}");
    }
}

/// Sum a broadcast gradient back to `dims` (leading dims dropped, size-1 dims kept).
#[cfg(feature = "mkl")]
fn sum_to(g: &Tensor, dims: &[usize]) -> Tensor {
    let mut g = g.clone();
    while g.rank() > dims.len() {
        g = g.sum(0).unwrap();
    }
    for (d, &n) in dims.iter().enumerate() {
        if n == 1 && g.dim(d).unwrap() != 1 {
            g = g.sum_keepdim(d).unwrap();
        }
    }
    g
}

/// The fixture backbones' patch features in bf16 against f32.
#[cfg(feature = "mkl")]
#[test]
fn backbone_features_stay_within_tolerance_of_f32() {
    use storm::backbones::clip::ClipVision;
    use storm::backbones::dinov2::{Dinov2, PosInterp};
    use storm::backbones::{Backbone, Weights};
    if !bf16_available() {
        return;
    }
    let dev = Device::Cpu;
    let dino = Dinov2::load(
        &Weights::from_path(&fixture("dinov2-tiny")).unwrap(),
        PosInterp::Transformers,
        DType::F32,
        &dev,
    )
    .unwrap();
    let clip = ClipVision::load(
        &Weights::from_path(&fixture("clip-tiny")).unwrap(),
        DType::F32,
        &dev,
    )
    .unwrap();
    let models: [(&str, &dyn Backbone); 2] = [("dinov2-tiny", &dino), ("clip-tiny", &clip)];
    let px = randn(&[2, 3, 224, 224], 7);
    for (name, m) in models {
        let f32_out = {
            let _g = Autocast::new(Precision::F32);
            m.patch_features(&px).unwrap()
        };
        let bf16_out = {
            let _g = Autocast::new(Precision::Bf16);
            m.patch_features(&px).unwrap()
        };
        let e = rel(&bf16_out, &f32_out);
        eprintln!("{name}: bf16 patch features, relative error {e:.2e}");
        assert!(e < 1e-2 && e > 0.0, "{name}: {e}");
    }
}

fn last_of(path: &std::path::Path, key: &str) -> Vec<f64> {
    common::read_jsonl(path)
        .iter()
        .filter_map(|v| v.get(key).and_then(|x| x.as_f64()))
        .collect()
}

/// configs/pretrain-cpu.toml on synth scenes through the binary, f32 and `--precision bf16` from
/// the same seed: the reconstruction-loss curves agree within 10 % per 50-step window.
/// `STORM_BF16_STEPS` sets the length (default 200; the check is 2,000).
#[cfg(feature = "mkl")]
#[test]
fn pretrain_loss_curve_in_bf16_follows_f32() {
    if !bf16_available() {
        return;
    }
    let steps: usize = std::env::var("STORM_BF16_STEPS")
        .ok()
        .map(|s| s.parse().expect("STORM_BF16_STEPS is a number"))
        .unwrap_or(200);
    let root = tmp_dir("bf16-loss-curve");
    let s = |p: &std::path::Path| p.display().to_string();
    let data = root.join("synth");
    let (ok, _, err) = common::storm(&[
        "synth",
        "--out",
        &s(&data),
        "--images",
        "200",
        "--size",
        "128",
    ]);
    assert!(ok, "{err}");
    let steps_s = steps.to_string();
    let run = |precision: &str| -> std::path::PathBuf {
        let out = root.join(precision);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_storm"))
            .args([
                "pretrain",
                "--config",
                "configs/pretrain-cpu.toml",
                "--data",
                &s(&data),
                "--out",
                &s(&out),
                "--steps",
                &steps_s,
                "--precision",
                precision,
                "--quiet",
            ])
            .env("STORM_CACHE", root.join("cache"))
            .env(precision::FORCE_BF16_ENV, "1")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let (f, b) = (run("f32"), run("bf16"));
    let cfg = std::fs::read_to_string(b.join("config.toml")).unwrap();
    assert!(cfg.contains("precision = \"bf16\""), "{cfg}");
    let (lf, lb) = (
        last_of(&f.join("metrics.jsonl"), "l_rec"),
        last_of(&b.join("metrics.jsonl"), "l_rec"),
    );
    assert_eq!((lf.len(), lb.len()), (steps, steps));
    assert_ne!(
        lf, lb,
        "bf16 ran exactly as f32: the precision did not apply"
    );
    let mut worst = 0f64;
    for (wf, wb) in lf.chunks(50).zip(lb.chunks(50)) {
        let (mf, mb) = (
            wf.iter().sum::<f64>() / wf.len() as f64,
            wb.iter().sum::<f64>() / wb.len() as f64,
        );
        worst = worst.max((mb - mf).abs() / mf);
    }
    eprintln!(
        "{steps} steps: l_rec f32 {:.4} → {:.4}, bf16 {:.4} → {:.4}; worst 50-step window {:.2} %",
        lf[0],
        lf[steps - 1],
        lb[0],
        lb[steps - 1],
        worst * 100.0
    );
    assert!(
        worst < 0.10,
        "l_rec windows differ by up to {:.1} %",
        worst * 100.0
    );
}

/// `--precision bf16` either runs bf16 and says so in the bench's JSON, or (a build without
/// `mkl`, a CPU without the instructions) runs f32 with a warning that names the reason;
/// `STORM_FORCE_BF16=1` runs it on such a CPU too (in the `mkl` build).
#[test]
fn precision_is_recorded_or_falls_back_with_a_reason() {
    let bench = |force: bool| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_storm"));
        c.args([
            "bench",
            "pretrain-step",
            "--precision",
            "bf16",
            "--batch",
            "2",
            "--patches",
            "16",
            "--feat",
            "32",
            "--clip-dim",
            "16",
            "--dec-hidden",
            "32",
            "--iters",
            "1",
        ]);
        if force {
            c.env(precision::FORCE_BF16_ENV, "1");
        } else {
            c.env_remove(precision::FORCE_BF16_ENV);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let mkl = cfg!(feature = "mkl");
    for force in [false, true] {
        let (out, err) = bench(force);
        match precision::bf16_support(mkl, precision::cpu_has_bf16_gemm(), force) {
            None => {
                assert!(out.contains("\"precision\":\"bf16\""), "{out}");
                assert!(!err.contains("warning"), "{err}");
            }
            Some(why) => {
                assert!(out.contains("\"precision\":\"f32\""), "{out}");
                assert!(
                    err.contains("precision bf16 asked for, running f32") && err.contains(why),
                    "{err}"
                );
            }
        }
    }
    let (ok, _, err) = common::storm(&["bench", "pretrain-step", "--precision", "fp8"]);
    assert!(!ok && err.contains("fp8"), "{err}");
}
