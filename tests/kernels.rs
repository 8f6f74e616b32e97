//! The fused CPU kernels of `storm::nn::fused` against the composites written with candle ops:
//! values and gradients (of a random linear functional of the output, so every output element
//! has a different weight) on several shapes, non-contiguous inputs, masked rows, and sizes above
//! the parallel threshold. Tolerance: `|fused − composite| ≤ 2e-5 · (1 + max|composite|)`,
//! elementwise, for values and for every gradient (f32 rounding of different summation orders).

mod common;

use candle_core::{DType, Device, Tensor, Var, D};
use storm::nn::fused::{self, Gelu};

const TOL: f32 = 2e-5;

fn close(what: &str, got: &Tensor, want: &Tensor) {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes");
    let scale = want
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let diff = common::max_abs_diff(got, want);
    assert!(
        diff <= TOL * (1.0 + scale),
        "{what}: max |fused − composite| = {diff:e} (scale {scale})"
    );
}

/// A random tensor of `shape`, made non-contiguous when `strided` (drawn transposed, then
/// transposed back: same shape, swapped strides in the last two dims).
fn input(shape: &[usize], seed: u64, strided: bool) -> Tensor {
    let dev = Device::Cpu;
    let n: usize = shape.iter().product();
    // A fixed LCG: the same values on every run, without depending on candle's RNG.
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let data: Vec<f32> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 6.0
        })
        .collect();
    let l = shape.len();
    // A transpose with a size-1 dim is still contiguous: those shapes stay plain.
    if strided && l >= 2 && shape[l - 1] > 1 && shape[l - 2] > 1 {
        let mut t = shape.to_vec();
        t.swap(l - 1, l - 2);
        let x = Tensor::from_vec(data, t, &dev)
            .unwrap()
            .transpose(l - 2, l - 1)
            .unwrap();
        assert!(!x.is_contiguous());
        x
    } else {
        Tensor::from_vec(data, shape, &dev).unwrap()
    }
}

/// Gradients of `Σ f(x) ⊙ r` (r fixed random) for x and the extra parameters. A strided `x` is
/// fed as the transposed view of a contiguous variable, so the kernel sees a non-contiguous
/// input with a graph behind it; its gradient is brought back to x's layout.
fn grads(
    x: &Tensor,
    params: &[Tensor],
    f: impl Fn(&Tensor, &[Tensor]) -> Tensor,
) -> (Tensor, Tensor, Vec<Tensor>) {
    let l = x.rank();
    let strided = !x.is_contiguous();
    let base = if strided {
        Var::from_tensor(&x.transpose(l - 2, l - 1).unwrap().contiguous().unwrap()).unwrap()
    } else {
        Var::from_tensor(x).unwrap()
    };
    let xin = if strided {
        let v = base.as_tensor().transpose(l - 2, l - 1).unwrap();
        assert!(!v.is_contiguous());
        v
    } else {
        base.as_tensor().clone()
    };
    let pv: Vec<Var> = params
        .iter()
        .map(|p| Var::from_tensor(p).unwrap())
        .collect();
    let pt: Vec<Tensor> = pv.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&xin, &pt);
    let r = input(y.dims(), 99, false);
    let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gx = g.get(base.as_tensor()).expect("x gets a gradient");
    let gx = if strided {
        gx.transpose(l - 2, l - 1).unwrap()
    } else {
        gx.clone()
    };
    let gp = pv
        .iter()
        .map(|v| {
            g.get(v.as_tensor())
                .expect("every parameter gets a gradient")
                .clone()
        })
        .collect();
    (y.detach(), gx, gp)
}

const SHAPES: &[&[usize]] = &[
    &[1, 5],
    &[3, 7, 13],
    &[2, 6, 50, 50], // attention logits (B, heads, T, T)
    &[8, 7, 64],     // slot-axis softmax, decoder alpha (B, K, N)
    &[4, 197, 384],  // ViT-S tokens: above the parallel threshold
    &[2, 3, 130],    // widths that are not a multiple of 8
];

#[test]
fn softmax_matches_composite_on_every_dim() {
    for (i, shape) in SHAPES.iter().enumerate() {
        for strided in [false, true] {
            let x = input(shape, i as u64, strided);
            for dim in 0..shape.len() {
                let what = format!("softmax {shape:?} dim {dim} strided {strided}");
                let (y1, g1, _) = grads(&x, &[], |x, _| fused::softmax(x, dim).unwrap());
                let (y2, g2, _) = grads(&x, &[], |x, _| fused::softmax_composite(x, dim).unwrap());
                close(&format!("{what}: value"), &y1, &y2);
                close(&format!("{what}: dx"), &g1, &g2);
            }
        }
    }
}

#[test]
fn softmax_handles_masked_entries() {
    // A causal mask as in the policy's decoder: −∞ above the diagonal gives exact zeros.
    let t = 9;
    let mask = storm::nn::attention::causal_mask(t, &Device::Cpu).unwrap();
    let x = input(&[2, 3, t, t], 7, false).broadcast_add(&mask).unwrap();
    let (y1, g1, _) = grads(&x, &[], |x, _| fused::softmax(x, D::Minus1).unwrap());
    let (y2, g2, _) = grads(&x, &[], |x, _| fused::softmax_composite(x, 3).unwrap());
    close("masked softmax value", &y1, &y2);
    close("masked softmax dx", &g1, &g2);
    let above: f32 = y1.i_upper(t).sum_all().unwrap().to_scalar().unwrap();
    assert_eq!(above, 0.0, "masked entries must be exactly 0");
    let rows = y1.sum(D::Minus1).unwrap();
    close("rows sum to 1", &rows, &rows.ones_like().unwrap());
}

/// The strictly-upper-triangular part of the last two dims.
trait Upper {
    fn i_upper(&self, t: usize) -> Tensor;
}
impl Upper for Tensor {
    fn i_upper(&self, t: usize) -> Tensor {
        let m: Vec<f32> = (0..t * t)
            .map(|k| if k % t > k / t { 1.0 } else { 0.0 })
            .collect();
        let m = Tensor::from_vec(m, (t, t), &Device::Cpu).unwrap();
        self.broadcast_mul(&m).unwrap()
    }
}

#[test]
fn layer_norm_matches_composite_with_gradients() {
    for (i, shape) in SHAPES.iter().enumerate() {
        let d = *shape.last().unwrap();
        let w = ((input(&[d], 100 + i as u64, false) * 0.3).unwrap() + 1.0).unwrap();
        let b = (input(&[d], 200 + i as u64, false) * 0.1).unwrap();
        for strided in [false, true] {
            for eps in [1e-5, 1e-6] {
                let x = input(shape, i as u64, strided);
                let what = format!("layer_norm {shape:?} strided {strided} eps {eps}");
                let (y1, g1, p1) = grads(&x, &[w.clone(), b.clone()], |x, p| {
                    fused::layer_norm(x, &p[0], &p[1], eps).unwrap()
                });
                let (y2, g2, p2) = grads(&x, &[w.clone(), b.clone()], |x, p| {
                    fused::layer_norm_composite(x, &p[0], &p[1], eps).unwrap()
                });
                close(&format!("{what}: value"), &y1, &y2);
                close(&format!("{what}: dx"), &g1, &g2);
                close(&format!("{what}: dweight"), &p1[0], &p2[0]);
                close(&format!("{what}: dbias"), &p1[1], &p2[1]);
            }
        }
    }
}

#[test]
fn layer_norm_keeps_large_mean_tokens_two_pass() {
    // Mean 300, spread ~1 (as on pretrained DINOv2's outlier tokens): the fused kernel must be
    // as exact as the two-pass composite, which the one-pass E[x²] − E[x]² is not.
    let d = 384;
    let vals: Vec<f32> = (0..d)
        .map(|i| 300.0 + ((i * 37 % 101) as f32 / 50.0 - 1.0))
        .collect();
    let x = Tensor::from_vec(vals, (1, d), &Device::Cpu).unwrap();
    let w = Tensor::ones(d, DType::F32, &Device::Cpu).unwrap();
    let b = Tensor::zeros(d, DType::F32, &Device::Cpu).unwrap();
    let y1 = fused::layer_norm(&x, &w, &b, 1e-6).unwrap();
    let y2 = fused::layer_norm_composite(&x, &w, &b, 1e-6).unwrap();
    let diff: f32 = (y1 - y2)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert!(diff < 1e-4, "fused two-pass vs composite two-pass: {diff}");
}

#[test]
fn gelus_match_composite_with_gradients() {
    for kind in [Gelu::Erf, Gelu::Tanh, Gelu::Quick] {
        for (i, shape) in SHAPES.iter().enumerate() {
            for strided in [false, true] {
                let x = input(shape, 300 + i as u64, strided);
                let what = format!("{kind:?} {shape:?} strided {strided}");
                let (y1, g1, _) = grads(&x, &[], |x, _| kind.forward(x).unwrap());
                let (y2, g2, _) = grads(&x, &[], |x, _| fused::gelu_composite(kind, x).unwrap());
                close(&format!("{what}: value"), &y1, &y2);
                close(&format!("{what}: dx"), &g1, &g2);
            }
        }
    }
}

#[test]
fn frozen_inputs_build_no_graph() {
    // Without a Var behind the input the kernels record nothing (the frozen backbones' path).
    let x = input(&[2, 5, 16], 1, false);
    let w = Tensor::ones(16, DType::F32, &Device::Cpu).unwrap();
    let b = Tensor::zeros(16, DType::F32, &Device::Cpu).unwrap();
    assert!(!fused::softmax(&x, 1).unwrap().track_op());
    assert!(!fused::layer_norm(&x, &w, &b, 1e-6).unwrap().track_op());
    assert!(!Gelu::Erf.forward(&x).unwrap().track_op());
}

#[test]
fn other_dtypes_take_the_composite() {
    // f64 is not fused: it must still compute the same function.
    let x = input(&[3, 11], 5, false);
    let y32 = fused::softmax(&x, 1).unwrap();
    let y64 = fused::softmax(&x.to_dtype(DType::F64).unwrap(), 1)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    close("f64 softmax", &y64, &y32);
    let g64 = Gelu::Quick
        .forward(&x.to_dtype(DType::F64).unwrap())
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    close("f64 quick_gelu", &g64, &Gelu::Quick.forward(&x).unwrap());
}

#[test]
fn add_bias_matches_broadcast_add_with_gradients() {
    for shape in [&[1usize, 5][..], &[3, 7, 13], &[700, 130], &[2, 64, 384]] {
        let d = *shape.last().unwrap();
        let bias = input(&[d], 400, false);
        for strided in [false, true] {
            let x = input(shape, 401, strided);
            let what = format!("add_bias {shape:?} strided {strided}");
            let (y1, g1, p1) = grads(&x, std::slice::from_ref(&bias), |x, p| {
                fused::add_bias(x, &p[0]).unwrap()
            });
            let (y2, g2, p2) = grads(&x, std::slice::from_ref(&bias), |x, p| {
                x.broadcast_add(&p[0]).unwrap()
            });
            close(&format!("{what}: value"), &y1, &y2);
            close(&format!("{what}: dx"), &g1, &g2);
            close(&format!("{what}: dbias"), &p1[0], &p2[0]);
        }
    }
}

#[test]
fn broadcast_add_relu_matches_composite_with_gradients() {
    // (B, K, H) slots and (N, H) positions, small and above the parallel threshold.
    for (b, k, n, h) in [(1, 1, 3, 5), (2, 7, 16, 24), (4, 7, 64, 130)] {
        let a = input(&[b, k, h], 500, false);
        let p = input(&[n, h], 501, false);
        let what = format!("broadcast_add_relu ({b}, {k}, {n}, {h})");
        let (y1, g1, q1) = grads(&a, std::slice::from_ref(&p), |a, p| {
            fused::broadcast_add_relu(a, &p[0]).unwrap()
        });
        let (y2, g2, q2) = grads(&a, std::slice::from_ref(&p), |a, p| {
            a.unsqueeze(2)
                .unwrap()
                .broadcast_add(&p[0].reshape((1, 1, n, h)).unwrap())
                .unwrap()
                .relu()
                .unwrap()
        });
        close(&format!("{what}: value"), &y1, &y2);
        close(&format!("{what}: da"), &g1, &g2);
        close(&format!("{what}: dp"), &q1[0], &q2[0]);
        // A strided slot input too (the kernel makes it contiguous).
        let at = input(&[b, h, k], 502, false).transpose(1, 2).unwrap();
        let (y3, g3, _) = grads(&at, std::slice::from_ref(&p), |a, p| {
            fused::broadcast_add_relu(a, &p[0]).unwrap()
        });
        let (y4, g4, _) = grads(&at, std::slice::from_ref(&p), |a, p| {
            a.unsqueeze(2)
                .unwrap()
                .broadcast_add(&p[0].reshape((1, 1, n, h)).unwrap())
                .unwrap()
                .relu()
                .unwrap()
        });
        close(&format!("{what} strided: value"), &y3, &y4);
        close(&format!("{what} strided: da"), &g3, &g4);
    }
}

/// The reductions across rows (LayerNorm's weight and bias gradients, a bias's column sums, the
/// decoder's position gradient) give the same bits on any thread count, so that a training run
/// resumed with other `--threads` continues exactly (tests/policy.rs resumes on another count).
#[test]
fn cross_row_gradients_are_the_same_bits_on_any_thread_count() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let x = input(&[4, 197, 384], 600, false);
            let (w, b) = (input(&[384], 601, false), input(&[384], 602, false));
            let (_, _, ln) = grads(&x, &[w, b], |x, p| {
                fused::layer_norm(x, &p[0], &p[1], 1e-6).unwrap()
            });
            let (_, _, bias) = grads(&x, &[input(&[384], 603, false)], |x, p| {
                fused::add_bias(x, &p[0]).unwrap()
            });
            let a = input(&[4, 7, 130], 604, false);
            let (_, _, pos) = grads(&a, &[input(&[64, 130], 605, false)], |a, p| {
                fused::broadcast_add_relu(a, &p[0]).unwrap()
            });
            [ln, bias, pos]
                .concat()
                .iter()
                .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect::<Vec<_>>()
        })
    };
    let one = run(1);
    for threads in [2, 3] {
        let many = run(threads);
        for (i, (a, b)) in one.iter().zip(&many).enumerate() {
            let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "gradient {i}: 1 thread vs {threads} differ");
        }
    }
}
