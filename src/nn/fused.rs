//! Fused CPU kernels, with backward passes, for the ops that candle 0.11 either runs as chains of
//! small elementwise kernels (each a pass over memory, a dispatch on its thread pool and a node of
//! the autograd graph) or does not differentiate at all: softmax over any dimension, LayerNorm
//! (two-pass variance), the GELU family (erf, tanh, OpenAI's quick_gelu), a Linear layer's bias
//! add (whose backward is a column sum), and the decoder's broadcast `slot + pos` sum with its
//! ReLU (whose backward is two reductions over the largest tensor of the stage-1 step).
//!
//! Each op is a candle `CustomOp` whose `cpu_fwd` runs one loop per row and whose `bwd` is itself
//! one fused kernel, so the backward of a softmax or LayerNorm costs one graph node instead of the
//! composite's ten. Rows are processed in parallel with rayon only above [`PAR_MIN`] elements: on
//! a 2-core machine the dispatch and join of a parallel loop costs more than a small op.
//!
//! The kernels cover `f32` on the CPU. Any other dtype or device (bf16 backbones, `--features
//! cuda`) takes the composite written with candle ops, which is also what the tests compare the
//! kernels against ([`softmax_composite`], [`layer_norm_composite`], [`gelu_composite`]).

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, D,
};
use rayon::prelude::*;

/// Below this many elements an op runs on the calling thread only.
pub const PAR_MIN: usize = 1 << 15;

/// Cross-row reductions (LayerNorm's weight and bias gradients, a bias's column sums, the decoder's
/// position gradient) are split into this many partial sums, summed in order, however many
/// threads run them: the result is then the same bits on 1 or 16 threads, which exact resume on
/// another thread count needs (rayon's `reduce` tree, or a split by thread count, is not).
const REDUCE_PARTS: usize = 8;

/// Run `work(first_row, rows_chunk)` over `out`, rows of `row` elements, as [`REDUCE_PARTS`]
/// chunks (fewer when there are fewer rows), in parallel when `parallel`; the partials come
/// back in row order.
fn partials<T: Send>(
    out: &mut [f32],
    row: usize,
    parallel: bool,
    work: impl Fn(usize, &mut [f32]) -> T + Sync + Send,
) -> Vec<T> {
    let rows = out.len() / row.max(1);
    let per = rows.div_ceil(REDUCE_PARTS).max(1);
    if parallel && rayon::current_num_threads() > 1 && rows > 1 {
        out.par_chunks_mut(per * row)
            .enumerate()
            .map(|(i, c)| work(i * per, c))
            .collect()
    } else {
        out.chunks_mut(per * row)
            .enumerate()
            .map(|(i, c)| work(i * per, c))
            .collect()
    }
}

/// Whether the fused kernels apply to `t` (f32 on the CPU).
fn fusable(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// The contiguous f32 slice a kernel reads; the wrappers make every input contiguous first.
fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => bail!("{op}: fused kernel expects f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{op}: fused kernel expects a contiguous input"),
    }
}

/// Run `f(first_block, out_chunk)` over `out` split into blocks of `block` elements, in parallel
/// (several blocks per task) when the tensor is large enough to pay for it.
fn for_blocks(out: &mut [f32], block: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if block == 0 || out.is_empty() {
        return;
    }
    let blocks = out.len() / block;
    let threads = rayon::current_num_threads();
    if out.len() < PAR_MIN || threads < 2 || blocks < 2 {
        f(0, out);
        return;
    }
    // A few tasks per thread so that an uneven split does not leave a core idle.
    let per_task = blocks.div_ceil(threads * 4).max(1);
    out.par_chunks_mut(per_task * block)
        .enumerate()
        .for_each(|(i, chunk)| f(i * per_task, chunk));
}

/// Sum with eight independent accumulators, which the compiler keeps in one SIMD register
/// (a single running sum is a serial dependency chain it may not reorder).
#[inline]
fn sum(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let mut chunks = xs.chunks_exact(8);
    for c in &mut chunks {
        for i in 0..8 {
            acc[i] += c[i];
        }
    }
    let tail: f32 = chunks.remainder().iter().sum();
    acc.iter().sum::<f32>() + tail
}

/// `Σ aᵢ bᵢ` with the same eight-lane accumulation as [`sum`].
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    acc.iter().sum::<f32>() + tail
}

/// `(outer, n, inner)`: the shape seen as blocks of `n` rows of `inner` elements, reduced over n.
fn split_at_dim(shape: &Shape, dim: usize) -> (usize, usize, usize) {
    let dims = shape.dims();
    let outer = dims[..dim].iter().product();
    let inner = dims[dim + 1..].iter().product();
    (outer, dims[dim], inner)
}

// ---------------------------------------------------------------------------------------------
// Softmax over one dimension.

/// `softmax(x)` over dimension `dim`: fused on f32 CPU tensors (any dimension, not only the
/// last: the slot axis of slot attention and the decoder's alpha masks), the composite elsewhere.
pub fn softmax<Dm: candle_core::shape::Dim>(x: &Tensor, dim: Dm) -> Result<Tensor> {
    let dim = dim.to_index(x.shape(), "softmax")?;
    if !fusable(x) {
        return softmax_composite(x, dim);
    }
    x.contiguous()?.apply_op1(Softmax { dim })
}

/// The definition with candle ops: `exp(x − max) / Σ exp(x − max)`.
pub fn softmax_composite(x: &Tensor, dim: usize) -> Result<Tensor> {
    candle_nn::ops::softmax(x, dim)
}

struct Softmax {
    dim: usize,
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "storm-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let (_, n, inner) = split_at_dim(l.shape(), self.dim);
        let block = n * inner;
        let mut out = vec![0f32; x.len()];
        for_blocks(&mut out, block, |first, out| {
            let x = &x[first * block..first * block + out.len()];
            for (xb, yb) in x.chunks_exact(block).zip(out.chunks_exact_mut(block)) {
                softmax_block(xb, yb, inner);
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let g = g.contiguous()?;
        Ok(Some(y.apply_op2_no_bwd(&g, &SoftmaxBwd { dim: self.dim })?))
    }
}

/// One block `(n, inner)`: softmax over the n rows for each of the `inner` columns.
fn softmax_block(x: &[f32], y: &mut [f32], inner: usize) {
    if inner == 1 {
        let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for (yi, &xi) in y.iter_mut().zip(x) {
            *yi = (xi - m).exp();
        }
        let r = 1.0 / sum(y);
        y.iter_mut().for_each(|v| *v *= r);
        return;
    }
    // Columns side by side: each pass is a contiguous, vectorisable loop over `inner`.
    let mut m = x[..inner].to_vec();
    for row in x.chunks_exact(inner).skip(1) {
        for (mi, &v) in m.iter_mut().zip(row) {
            *mi = mi.max(v);
        }
    }
    let mut s = vec![0f32; inner];
    for (yr, xr) in y.chunks_exact_mut(inner).zip(x.chunks_exact(inner)) {
        for j in 0..inner {
            let e = (xr[j] - m[j]).exp();
            yr[j] = e;
            s[j] += e;
        }
    }
    s.iter_mut().for_each(|v| *v = 1.0 / *v);
    for yr in y.chunks_exact_mut(inner) {
        for (v, r) in yr.iter_mut().zip(&s) {
            *v *= r;
        }
    }
}

/// `dx = y ⊙ (g − Σ_dim g ⊙ y)`.
struct SoftmaxBwd {
    dim: usize,
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "storm-softmax-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = slice(s1, l1, self.name())?;
        let g = slice(s2, l2, self.name())?;
        let (_, n, inner) = split_at_dim(l1.shape(), self.dim);
        let block = n * inner;
        let mut out = vec![0f32; y.len()];
        for_blocks(&mut out, block, |first, out| {
            let range = first * block..first * block + out.len();
            let (y, g) = (&y[range.clone()], &g[range]);
            for ((yb, gb), db) in y
                .chunks_exact(block)
                .zip(g.chunks_exact(block))
                .zip(out.chunks_exact_mut(block))
            {
                if inner == 1 {
                    let s = dot(yb, gb);
                    for ((d, &yv), &gv) in db.iter_mut().zip(yb).zip(gb) {
                        *d = yv * (gv - s);
                    }
                    continue;
                }
                let mut s = vec![0f32; inner];
                for (yr, gr) in yb.chunks_exact(inner).zip(gb.chunks_exact(inner)) {
                    for j in 0..inner {
                        s[j] += yr[j] * gr[j];
                    }
                }
                for ((dr, yr), gr) in db
                    .chunks_exact_mut(inner)
                    .zip(yb.chunks_exact(inner))
                    .zip(gb.chunks_exact(inner))
                {
                    for j in 0..inner {
                        dr[j] = yr[j] * (gr[j] - s[j]);
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

// ---------------------------------------------------------------------------------------------
// LayerNorm over the last dimension.

/// LayerNorm over the last dimension, `(x − mean) / √(var + eps) · weight + bias`, with the
/// variance in two passes (mean first, then the mean of `(x − mean)²`): the one-pass
/// `E[x²] − E[x]²` cancels catastrophically on tokens whose mean is large next to their spread
/// (see `nn::norm`). Fused on f32 CPU tensors, the composite elsewhere.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if !(fusable(x) && fusable(weight) && fusable(bias)) {
        return layer_norm_composite(x, weight, bias, eps);
    }
    let d = x.dim(D::Minus1)?;
    if weight.dims() != [d] || bias.dims() != [d] {
        bail!(
            "layer_norm: weight {:?} and bias {:?} must both be ({d}) for input {:?}",
            weight.dims(),
            bias.dims(),
            x.dims()
        );
    }
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps: eps as f32 },
    )
}

/// The definition with candle ops, in the same two passes.
pub fn layer_norm_composite(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    candle_nn::ops::layer_norm_slow(x, weight, bias, eps as f32)
}

struct LayerNormOp {
    eps: f32,
}

/// Mean and `1/√(var + eps)` of one row, two-pass.
#[inline]
fn row_stats(x: &[f32], eps: f32) -> (f32, f32) {
    let d = x.len() as f32;
    let mean = sum(x) / d;
    let mut acc = [0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for i in 0..8 {
            let v = c[i] - mean;
            acc[i] += v * v;
        }
    }
    let tail: f32 = chunks
        .remainder()
        .iter()
        .map(|v| (v - mean) * (v - mean))
        .sum();
    let var = (acc.iter().sum::<f32>() + tail) / d;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "storm-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let b = slice(s3, l3, self.name())?;
        let d = w.len();
        let mut out = vec![0f32; x.len()];
        for_blocks(&mut out, d, |first, out| {
            let x = &x[first * d..first * d + out.len()];
            for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
                let (mean, r) = row_stats(xr, self.eps);
                for j in 0..d {
                    yr[j] = (xr[j] - mean) * r * w[j] + b[j];
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = w.dim(0)?;
        let rows = x.elem_count() / d;
        // One kernel writes dx's rows followed by dweight and dbias as two more rows.
        let packed = x.apply_op3_no_bwd(w, &g.contiguous()?, &LayerNormBwd { eps: self.eps })?;
        let dx = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let dw = packed.narrow(0, rows, 1)?.reshape(d)?;
        let db = packed.narrow(0, rows + 1, 1)?.reshape(d)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// With `x̂ = (x − mean)·r` and `h = g ⊙ w`: `dx = r·(h − mean(h) − x̂·mean(h ⊙ x̂))`,
/// `dweight = Σ_rows g ⊙ x̂`, `dbias = Σ_rows g`. Output `(rows + 2, D)`.
struct LayerNormBwd {
    eps: f32,
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "storm-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let g = slice(s3, l3, self.name())?;
        let d = w.len();
        let rows = x.len() / d;
        let mut out = vec![0f32; (rows + 2) * d];
        let (dx, dwb) = out.split_at_mut(rows * d);
        // Each task returns its partial (dweight, dbias); they are summed after the join.
        let work = |first: usize, dx: &mut [f32]| -> Vec<f32> {
            let mut part = vec![0f32; 2 * d];
            let (pw, pb) = part.split_at_mut(d);
            let mut h = vec![0f32; d];
            let mut xhat = vec![0f32; d];
            let n = dx.len() / d;
            for r in 0..n {
                let row = (first + r) * d..(first + r + 1) * d;
                let (xr, gr) = (&x[row.clone()], &g[row]);
                let (mean, rs) = row_stats(xr, self.eps);
                for j in 0..d {
                    xhat[j] = (xr[j] - mean) * rs;
                    h[j] = gr[j] * w[j];
                    pw[j] += gr[j] * xhat[j];
                    pb[j] += gr[j];
                }
                let mh = sum(&h) / d as f32;
                let mhx = dot(&h, &xhat) / d as f32;
                let dr = &mut dx[r * d..(r + 1) * d];
                for j in 0..d {
                    dr[j] = rs * (h[j] - mh - xhat[j] * mhx);
                }
            }
            part
        };
        let parts = partials(dx, d, x.len() >= PAR_MIN, work);
        for p in parts {
            for (o, v) in dwb.iter_mut().zip(p) {
                *o += v;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((rows + 2, d))))
    }
}

// ---------------------------------------------------------------------------------------------
// GELU family.

/// Which GELU: the exact erf form (torch `nn.GELU()`, DINOv2 and the policy), the tanh
/// approximation (`gelu_pytorch_tanh`), or OpenAI CLIP's `x · σ(1.702 x)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gelu {
    Erf,
    Tanh,
    Quick,
}

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_TANH_C: f32 = 0.044_715;
const QUICK: f32 = 1.702;

impl Gelu {
    #[inline]
    fn f(self, x: f32) -> f32 {
        match self {
            Gelu::Erf => {
                0.5 * x
                    * (1.0 + candle_core::cpu::erf::erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
            }
            Gelu::Tanh => {
                0.5 * x * (1.0 + (SQRT_2_OVER_PI * x * (1.0 + GELU_TANH_C * x * x)).tanh())
            }
            Gelu::Quick => x / (1.0 + (-QUICK * x).exp()),
        }
    }

    /// d/dx of [`Self::f`].
    #[inline]
    fn df(self, x: f32) -> f32 {
        match self {
            Gelu::Erf => {
                // Φ(x) + x φ(x), φ the standard normal density.
                let cdf = 0.5
                    * (1.0 + candle_core::cpu::erf::erf_f32(x * std::f32::consts::FRAC_1_SQRT_2));
                cdf + x * (-0.5 * x * x).exp() * 0.398_942_3
            }
            Gelu::Tanh => {
                let u = SQRT_2_OVER_PI * x * (1.0 + GELU_TANH_C * x * x);
                let t = u.tanh();
                let du = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_TANH_C * x * x);
                0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du
            }
            Gelu::Quick => {
                let s = 1.0 / (1.0 + (-QUICK * x).exp());
                s + QUICK * x * s * (1.0 - s)
            }
        }
    }

    /// Apply to `x`: fused on f32 CPU tensors, the composite elsewhere.
    pub fn forward(self, x: &Tensor) -> Result<Tensor> {
        if !fusable(x) {
            return gelu_composite(self, x);
        }
        x.contiguous()?.apply_op1(GeluOp(self))
    }
}

/// The definitions with candle ops (candle's own `gelu_erf`/`gelu`, which differentiate).
pub fn gelu_composite(kind: Gelu, x: &Tensor) -> Result<Tensor> {
    match kind {
        Gelu::Erf => x.gelu_erf(),
        Gelu::Tanh => x.gelu(),
        Gelu::Quick => x * candle_nn::ops::sigmoid(&(x * QUICK as f64)?)?,
    }
}

struct GeluOp(Gelu);

/// Elementwise map in blocks of 4096, in parallel above [`PAR_MIN`].
fn map_elementwise(out: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    let block = 4096.min(out.len().max(1));
    if out.len() % block != 0 {
        // for_blocks needs whole blocks: run the tail on this thread.
        let whole = out.len() / block * block;
        let (head, tail) = out.split_at_mut(whole);
        for_blocks(head, block, |first, o| f(first * block, o));
        f(whole, tail);
    } else {
        for_blocks(out, block, |first, o| f(first * block, o));
    }
}

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "storm-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let mut out = vec![0f32; x.len()];
        let kind = self.0;
        map_elementwise(&mut out, |start, o| {
            let x = &x[start..start + o.len()];
            for (v, &xi) in o.iter_mut().zip(x) {
                *v = kind.f(xi);
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            x.apply_op2_no_bwd(&g.contiguous()?, &GeluBwd(self.0))?,
        ))
    }
}

/// `dx = g · gelu'(x)`.
struct GeluBwd(Gelu);

impl CustomOp2 for GeluBwd {
    fn name(&self) -> &'static str {
        "storm-gelu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let g = slice(s2, l2, self.name())?;
        let mut out = vec![0f32; x.len()];
        let kind = self.0;
        map_elementwise(&mut out, |start, o| {
            let range = start..start + o.len();
            let (x, g) = (&x[range.clone()], &g[range]);
            for ((v, &xi), &gi) in o.iter_mut().zip(x).zip(g) {
                *v = gi * kind.df(xi);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

// ---------------------------------------------------------------------------------------------
// Broadcast bias add, and the decoder's slot + position sum with its ReLU.

/// Column sums of a row-major `(rows, d)` slice, in parallel over row blocks when large.
fn column_sums(g: &[f32], d: usize) -> Vec<f32> {
    let rows = g.len() / d;
    let part = |r0: usize, r1: usize| {
        let mut acc = vec![0f32; d];
        for row in g[r0 * d..r1 * d].chunks_exact(d) {
            for (a, v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
        acc
    };
    // Fixed partials summed in order ([`REDUCE_PARTS`]): the same bits on any thread count.
    let per = rows.div_ceil(REDUCE_PARTS).max(1);
    let chunk = |t: usize| part((t * per).min(rows), ((t + 1) * per).min(rows));
    let parts: Vec<Vec<f32>> = if g.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        (0..REDUCE_PARTS).into_par_iter().map(chunk).collect()
    } else {
        (0..REDUCE_PARTS).map(chunk).collect()
    };
    let mut acc = vec![0f32; d];
    for p in parts {
        acc.iter_mut().zip(p).for_each(|(x, y)| *x += y);
    }
    acc
}

/// `y + bias` with `bias` `(D)` broadcast over every leading dimension of `y` `(…, D)` (a
/// Linear layer's bias). Its backward passes the gradient through and sums it over the rows in
/// one pass, where candle's broadcast backward runs a strided reduction.
pub fn add_bias(y: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if !(fusable(y) && fusable(bias)) || bias.rank() != 1 {
        return y.broadcast_add(bias);
    }
    let d = bias.dim(0)?;
    if y.dim(D::Minus1)? != d {
        bail!("add_bias: bias ({d}) for input {:?}", y.dims());
    }
    y.contiguous()?.apply_op2(&bias.contiguous()?, AddBias)
}

struct AddBias;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "storm-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = slice(s1, l1, self.name())?;
        let b = slice(s2, l2, self.name())?;
        let d = b.len();
        let mut out = vec![0f32; y.len()];
        for_blocks(&mut out, d, |first, out| {
            let y = &y[first * d..first * d + out.len()];
            for (o, yr) in out.chunks_exact_mut(d).zip(y.chunks_exact(d)) {
                for j in 0..d {
                    o[j] = yr[j] + b[j];
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _y: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let d = b.dim(0)?;
        let db = g.apply_op1_no_bwd(&ColumnSums)?.reshape(d)?;
        Ok((Some(g), Some(db)))
    }
}

/// `(…, D)` → `(1, D)`: the sum over all rows.
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "storm-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = slice(s, l, self.name())?;
        let d = *l.shape().dims().last().unwrap_or(&1);
        Ok((CpuStorage::F32(column_sums(g, d)), Shape::from((1, d))))
    }
}

/// `relu(a[b, k] + p[n])` `(B, K, N, H)` for `a` `(B, K, H)` and `p` `(N, H)`: the decoder's first
/// layer applied to `slot + pos` as `W·slot + (W·pos + bias)`, then its ReLU, in one pass. The
/// backward masks the gradient by the output's sign and sums it over N (for `a`) and over B·K
/// (for `p`) in the same pass, instead of three passes over the `(B, K, N, H)` tensor.
pub fn broadcast_add_relu(a: &Tensor, p: &Tensor) -> Result<Tensor> {
    let (_, _, h) = a.dims3()?;
    let (n, hp) = p.dims2()?;
    if h != hp {
        bail!("broadcast_add_relu: widths {h} and {hp} differ");
    }
    if !(fusable(a) && fusable(p)) {
        return a
            .unsqueeze(2)?
            .broadcast_add(&p.reshape((1, 1, n, h))?)?
            .relu();
    }
    a.contiguous()?
        .apply_op2(&p.contiguous()?, BroadcastAddRelu)
}

struct BroadcastAddRelu;

impl CustomOp2 for BroadcastAddRelu {
    fn name(&self) -> &'static str {
        "storm-broadcast-add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let a = slice(s1, l1, self.name())?;
        let p = slice(s2, l2, self.name())?;
        let (b, k, h) = l1.shape().dims3()?;
        let n = l2.shape().dims()[0];
        let mut out = vec![0f32; b * k * n * h];
        // One block per (b, k): N rows of `a[b, k] + p[n]`.
        for_blocks(&mut out, n * h, |first, out| {
            for (i, blk) in out.chunks_exact_mut(n * h).enumerate() {
                let ar = &a[(first + i) * h..(first + i + 1) * h];
                for (o, pr) in blk.chunks_exact_mut(h).zip(p.chunks_exact(h)) {
                    for j in 0..h {
                        o[j] = (ar[j] + pr[j]).max(0.0);
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, k, n, h))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        p: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, k, h) = a.dims3()?;
        let n = p.dim(0)?;
        let packed = res.apply_op2_no_bwd(&g.contiguous()?, &BroadcastAddReluBwd)?;
        let da = packed.narrow(0, 0, b * k)?.reshape((b, k, h))?;
        let dp = packed.narrow(0, b * k, n)?;
        Ok((Some(da), Some(dp)))
    }
}

/// From the output `y` `(B, K, N, H)` and its gradient: `(B·K + N, H)`, the rows of `da`
/// (`Σ_n g·[y > 0]`) followed by those of `dp` (`Σ_{b,k} g·[y > 0]`).
struct BroadcastAddReluBwd;

impl CustomOp2 for BroadcastAddReluBwd {
    fn name(&self) -> &'static str {
        "storm-broadcast-add-relu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = slice(s1, l1, self.name())?;
        let g = slice(s2, l2, self.name())?;
        let dims = l1.shape().dims();
        let (bk, n, h) = (dims[0] * dims[1], dims[2], dims[3]);
        let mut out = vec![0f32; (bk + n) * h];
        let (da, dp) = out.split_at_mut(bk * h);
        // Each task: a range of (b, k) blocks, writing their `da` rows and a partial `dp`.
        let work = |first: usize, da: &mut [f32]| -> Vec<f32> {
            let mut part = vec![0f32; n * h];
            for (i, dar) in da.chunks_exact_mut(h).enumerate() {
                let base = (first + i) * n * h;
                let (yb, gb) = (&y[base..base + n * h], &g[base..base + n * h]);
                for ((yr, gr), pr) in yb
                    .chunks_exact(h)
                    .zip(gb.chunks_exact(h))
                    .zip(part.chunks_exact_mut(h))
                {
                    for j in 0..h {
                        let v = if yr[j] > 0.0 { gr[j] } else { 0.0 };
                        dar[j] += v;
                        pr[j] += v;
                    }
                }
            }
            part
        };
        // Each of the (at most REDUCE_PARTS) tasks holds an N × H partial sum.
        let parts = partials(da, h, y.len() >= PAR_MIN, work);
        for part in parts {
            dp.iter_mut().zip(part).for_each(|(o, v)| *o += v);
        }
        Ok((CpuStorage::F32(out), Shape::from((bk + n, h))))
    }
}
