//! Fused multi-head attention, `softmax(q kᵀ·scale + mask) v`, forward and backward, for f32 on
//! the CPU: the one kernel behind [`super::attention::multi_head`] (DINOv2, CLIP's two towers,
//! the policy's transformer).
//!
//! The composite (`attention::multi_head_composite`) copies q, k and v into a `(B, H, T, d)`
//! layout, scales q in another pass, writes the whole `(B, H, Tq, Tk)` score tensor, softmaxes it
//! into a second one, and copies the `(B, H, Tq, d)` product back into `(B, Tq, D)`: at batch 8
//! on ViT-S that is 2 × 12.7 MB of scores per layer, out of cache, plus five copies of the
//! activations. Here each task takes one (batch, head, block of query rows): the block's scores
//! (`QB × Tk`, tens of KB) are computed by a gemm that reads q and k in place (the head is a
//! column offset and a row stride, not a copy), softmaxed in place while still in cache, and
//! multiplied by v straight into the head's columns of the `(B, Tq, D)` output.
//!
//! The backward recomputes each block's probabilities from q and k (the forward keeps nothing
//! but its output) and runs, per (batch, head), over the query blocks in order:
//! `dP = dO·vᵀ`, `dS = P ⊙ (dP − Σ_j P ⊙ dP)`, `dq = scale·dS·k`, `dk += scale·dSᵀ·q`,
//! `dv += Pᵀ·dO`. Every task's arithmetic is fixed by the shapes alone, so the result is the
//! same bits on any number of threads (exact resume needs that).

use std::sync::Arc;

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

use super::simd;

/// Multiply-adds of the two products below which the kernel runs on the calling thread (the
/// policy's short sequences: a rayon dispatch costs more than the work).
const PAR_MIN_FLOPS: usize = 1 << 20;

/// Scores kept per task: the query block holds about this many f32 (64 KB, in L2 with the
/// block's q rows and the head's k and v).
const BLOCK_SCORES: usize = 16 * 1024;

/// The shapes of one call.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    tq: usize,
    tk: usize,
    d: usize,
    heads: usize,
    hd: usize,
    /// Query rows per block.
    qb: usize,
}

impl Dims {
    fn new(b: usize, tq: usize, tk: usize, d: usize, heads: usize) -> Self {
        let qb = (BLOCK_SCORES / tk.max(1)).clamp(8, 256).min(tq.max(1));
        Self {
            b,
            tq,
            tk,
            d,
            heads,
            hd: d / heads,
            qb,
        }
    }

    fn q_blocks(&self) -> usize {
        self.tq.div_ceil(self.qb)
    }

    fn parallel(&self) -> bool {
        2 * self.b * self.heads * self.tq * self.tk * self.hd >= PAR_MIN_FLOPS
            && rayon::current_num_threads() > 1
    }
}

/// `softmax(q kᵀ·scale + mask) v` for `q` `(B, Tq, D)`, `k`, `v` `(B, Tk, D)`, `heads` heads of
/// `D / heads` columns, `mask` `(Tq, Tk)` additive (−∞ allowed). f32 CPU tensors only (the
/// caller checks); differentiable in q, k and v.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f32,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, tq, d) = q.dims3()?;
    let (bk, tk, dk) = k.dims3()?;
    if v.dims() != k.dims() || bk != b || dk != d || heads == 0 || d % heads != 0 {
        bail!(
            "attention: q {:?}, k {:?}, v {:?} with {heads} heads do not fit (B, T, D) with D a multiple of the heads",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    let mask = match mask {
        Some(m) => {
            if m.dims() != [tq, tk] {
                bail!("attention: mask {:?} for ({tq}, {tk}) scores", m.dims());
            }
            Some(Arc::new(
                m.to_dtype(candle_core::DType::F32)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            ))
        }
        None => None,
    };
    q.contiguous()?.apply_op3(
        &k.contiguous()?,
        &v.contiguous()?,
        FusedAttention { heads, scale, mask },
    )
}

struct FusedAttention {
    heads: usize,
    scale: f32,
    mask: Option<Arc<Vec<f32>>>,
}

/// The contiguous f32 slice of a kernel input.
fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => bail!("storm-attention: expects contiguous f32 inputs"),
    }
}

/// The f32 slice of a CPU tensor's storage (the backward reads its inputs in place).
fn cpu_slice<'a>(s: &'a Storage, l: &Layout) -> Result<&'a [f32]> {
    match s {
        Storage::Cpu(c) => slice(c, l),
        _ => bail!("storm-attention: backward on a non-CPU tensor"),
    }
}

/// A pointer the tasks share; each task writes only its own (rows, head columns) of it.
#[derive(Clone, Copy)]
struct Out(*mut f32);
// SAFETY: tasks write disjoint elements (see each use).
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

/// `dst (m × n) = beta·lhs·rhs (+ dst when accumulate)`, single-threaded, all operands given by
/// pointer and (row, column) strides.
///
/// # Safety
/// The pointers must address the full matrices at the given strides.
#[allow(clippy::too_many_arguments)]
unsafe fn mm(
    m: usize,
    n: usize,
    k: usize,
    dst: (*mut f32, isize, isize),
    lhs: (*const f32, isize, isize),
    rhs: (*const f32, isize, isize),
    beta: f32,
    accumulate: bool,
) {
    gemm(
        m,
        n,
        k,
        dst.0,
        dst.2,
        dst.1,
        accumulate,
        lhs.0,
        lhs.2,
        lhs.1,
        rhs.0,
        rhs.2,
        rhs.1,
        if accumulate { 1.0 } else { 0.0 },
        beta,
        false,
        false,
        false,
        Parallelism::None,
    )
}

/// Probabilities of query rows `q0 .. q0 + rows` of head `h` of batch `bi` into `p`
/// (`rows × Tk`): the scores by one gemm, then each row's masked, stable softmax in place.
fn probabilities(
    dm: &Dims,
    q: &[f32],
    k: &[f32],
    scale: f32,
    mask: Option<&[f32]>,
    (bi, h, q0, rows): (usize, usize, usize, usize),
    p: &mut [f32],
) {
    let (d, tk) = (dm.d as isize, dm.tk);
    let qp = q[(bi * dm.tq + q0) * dm.d + h * dm.hd..].as_ptr();
    let kp = k[bi * tk * dm.d + h * dm.hd..].as_ptr();
    // SAFETY: q rows q0.. of batch bi, head columns; kᵀ read as (hd × Tk) with row stride 1 and
    // column stride D; p holds rows × Tk.
    unsafe {
        mm(
            rows,
            tk,
            dm.hd,
            (p.as_mut_ptr(), tk as isize, 1),
            (qp, d, 1),
            (kp, 1, d),
            scale,
            false,
        )
    }
    for (r, row) in p[..rows * tk].chunks_exact_mut(tk).enumerate() {
        if let Some(m) = mask {
            let mr = &m[(q0 + r) * tk..(q0 + r + 1) * tk];
            row.iter_mut().zip(mr).for_each(|(s, &a)| *s += a);
        }
        simd::softmax_row(row);
    }
}

impl CustomOp3 for FusedAttention {
    fn name(&self) -> &'static str {
        "storm-attention"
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
        let (q, k, v) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let (b, tq, d) = l1.shape().dims3()?;
        let tk = l2.shape().dims()[1];
        let dm = Dims::new(b, tq, tk, d, self.heads);
        let mut out = vec![0f32; b * tq * d];
        let o = Out(out.as_mut_ptr());
        let mask = self.mask.as_deref().map(|m| m.as_slice());
        let nqb = dm.q_blocks();
        let task = |p: &mut Vec<f32>, t: usize| {
            let (bh, qi) = (t / nqb, t % nqb);
            let (bi, h) = (bh / dm.heads, bh % dm.heads);
            let q0 = qi * dm.qb;
            let rows = dm.qb.min(dm.tq - q0);
            probabilities(&dm, q, k, self.scale, mask, (bi, h, q0, rows), p);
            let vp = v[bi * tk * d + h * dm.hd..].as_ptr();
            let op = o;
            // SAFETY: this task alone writes rows q0..q0+rows, head columns, of batch bi.
            unsafe {
                mm(
                    rows,
                    dm.hd,
                    tk,
                    (op.0.add((bi * tq + q0) * d + h * dm.hd), d as isize, 1),
                    (p.as_ptr(), tk as isize, 1),
                    (vp, d as isize, 1),
                    1.0,
                    false,
                )
            }
        };
        let tasks = b * self.heads * nqb;
        let scratch = || vec![0f32; dm.qb * tk];
        if dm.parallel() {
            (0..tasks).into_par_iter().for_each_init(scratch, task);
        } else {
            let mut p = scratch();
            (0..tasks).for_each(|t| task(&mut p, t));
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let (dq, dk, dv) = {
            let (sq, lq) = q.storage_and_layout();
            let (sk, lk) = k.storage_and_layout();
            let (sv, lv) = v.storage_and_layout();
            let (sg, lg) = g.storage_and_layout();
            // The forward's inputs are contiguous f32 CPU tensors (`attention` made them so).
            self.backward(
                cpu_slice(&sq, lq)?,
                cpu_slice(&sk, lk)?,
                cpu_slice(&sv, lv)?,
                cpu_slice(&sg, lg)?,
                lq.shape().dims3()?,
                lk.shape().dims()[1],
            )?
        };
        let dev = q.device();
        Ok((
            Some(Tensor::from_vec(dq, q.shape(), dev)?),
            Some(Tensor::from_vec(dk, k.shape(), dev)?),
            Some(Tensor::from_vec(dv, v.shape(), dev)?),
        ))
    }
}

impl FusedAttention {
    /// `(dq, dk, dv)` from the inputs and the output's gradient `g` `(B, Tq, D)`.
    #[allow(clippy::type_complexity)]
    fn backward(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        g: &[f32],
        (b, tq, d): (usize, usize, usize),
        tk: usize,
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let dm = Dims::new(b, tq, tk, d, self.heads);
        let mut dq = vec![0f32; b * tq * d];
        let mut dk = vec![0f32; b * tk * d];
        let mut dv = vec![0f32; b * tk * d];
        let (oq, ok, ov) = (
            Out(dq.as_mut_ptr()),
            Out(dk.as_mut_ptr()),
            Out(dv.as_mut_ptr()),
        );
        let mask = self.mask.as_deref().map(|m| m.as_slice());
        let scale = self.scale;
        let ds = d as isize;
        let tki = tk as isize;
        // One task per (batch, head): it owns that head's columns of dq, dk and dv, and sums the
        // query blocks' contributions to dk and dv in block order.
        let task = |(p, dp): &mut (Vec<f32>, Vec<f32>), bh: usize| {
            let (bi, h) = (bh / dm.heads, bh % dm.heads);
            let col = h * dm.hd;
            let kv0 = bi * tk * d + col;
            for qi in 0..dm.q_blocks() {
                let q0 = qi * dm.qb;
                let rows = dm.qb.min(tq - q0);
                let qrow = (bi * tq + q0) * d + col;
                probabilities(&dm, q, k, scale, mask, (bi, h, q0, rows), p);
                let (o_q, o_k, o_v) = (oq, ok, ov);
                // SAFETY: g, q rows q0.. and k, v of batch bi at the head's columns; p, dp hold
                // rows × Tk; this task alone writes the head's columns of batch bi in dq, dk, dv.
                unsafe {
                    // dP = dO · vᵀ
                    mm(
                        rows,
                        tk,
                        dm.hd,
                        (dp.as_mut_ptr(), tki, 1),
                        (g[qrow..].as_ptr(), ds, 1),
                        (v[kv0..].as_ptr(), 1, ds),
                        1.0,
                        false,
                    );
                    // dv += Pᵀ · dO
                    mm(
                        tk,
                        dm.hd,
                        rows,
                        (o_v.0.add(kv0), ds, 1),
                        (p.as_ptr(), 1, tki),
                        (g[qrow..].as_ptr(), ds, 1),
                        1.0,
                        true,
                    );
                }
                for (pr, dr) in p[..rows * tk]
                    .chunks_exact(tk)
                    .zip(dp[..rows * tk].chunks_exact_mut(tk))
                {
                    let s = simd::dot(pr, dr);
                    dr.iter_mut().zip(pr).for_each(|(x, &y)| *x = y * (*x - s));
                }
                // SAFETY: as above.
                unsafe {
                    // dq = scale · dS · k
                    mm(
                        rows,
                        dm.hd,
                        tk,
                        (o_q.0.add(qrow), ds, 1),
                        (dp.as_ptr(), tki, 1),
                        (k[kv0..].as_ptr(), ds, 1),
                        scale,
                        false,
                    );
                    // dk += scale · dSᵀ · q
                    mm(
                        tk,
                        dm.hd,
                        rows,
                        (o_k.0.add(kv0), ds, 1),
                        (dp.as_ptr(), 1, tki),
                        (q[qrow..].as_ptr(), ds, 1),
                        scale,
                        true,
                    );
                }
            }
        };
        let scratch = || (vec![0f32; dm.qb * tk], vec![0f32; dm.qb * tk]);
        if dm.parallel() {
            (0..b * self.heads)
                .into_par_iter()
                .for_each_init(scratch, task);
        } else {
            let mut s = scratch();
            (0..b * self.heads).for_each(|t| task(&mut s, t));
        }
        Ok((dq, dk, dv))
    }
}
