//! The one matmul of storm's models: `(…, m, k) · (…, k, n)` with the batch dimensions broadcast
//! as candle's `broadcast_matmul` broadcasts them. Every linear layer, attention product and the
//! decoder call [`matmul`]; the precision ([`super::precision`]) decides what runs:
//!
//! - `f32`: candle's own matmul (gemm, or MKL's sgemm in the `mkl` build), exactly as before.
//! - `bf16`: [`Bf16Matmul`], a candle `CustomOp2` on MKL's `cblas_gemm_bf16bf16f32` (AMX tiles on
//!   this CPU): f32 tensors in and out, operands rounded to bf16 (round-to-nearest-even, as
//!   torch's cast) once per call, products accumulated in f32. Its backward is the same op:
//!   dA = dC·Bᵀ, dB = Aᵀ·dC, so training sees bf16 operands in all three gemms, as under
//!   `torch.autocast`. Transposed operands are passed to MKL as transpose flags, not copied.

use candle_core::{Result, Tensor};

use super::precision::{current, Precision};

/// `a · b` over the last two dimensions, batch dimensions broadcast, at the current precision.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    #[cfg(feature = "mkl")]
    if current() == Precision::Bf16
        && a.device().is_cpu()
        && a.dtype() == candle_core::DType::F32
        && b.dtype() == candle_core::DType::F32
    {
        return bf16::matmul(a, b);
    }
    #[cfg(not(feature = "mkl"))]
    let _ = (current(), Precision::F32); // bf16 is never current without MKL (see precision.rs)
    f32_matmul(a, b)
}

/// candle's matmul, with the broadcast only where the batch dimensions differ.
fn f32_matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (ra, rb) = (a.rank(), b.rank());
    if ra == rb && ra >= 2 && a.dims()[..ra - 2] == b.dims()[..rb - 2] {
        a.matmul(b)
    } else {
        a.broadcast_matmul(b)
    }
}

/// f32 → bf16 bits, round-to-nearest-even; NaN stays a (quiet) NaN. Written branch-free so the
/// loop over a slice vectorises; equal to `half::bf16::from_f32` (tested below).
#[inline(always)]
pub fn f32_to_bf16_bits(x: f32) -> u16 {
    let u = x.to_bits();
    let rounded = u.wrapping_add(0x7fff + ((u >> 16) & 1)) >> 16;
    let nan = (u & 0x7fff_ffff) > 0x7f80_0000;
    if nan {
        ((u >> 16) | 0x40) as u16
    } else {
        rounded as u16
    }
}

/// Round a slice to bf16 bits.
pub fn round_slice_to_bf16(src: &[f32], dst: &mut [u16]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = f32_to_bf16_bits(s);
    }
}

/// The values `x` takes after rounding to bf16 and back: the f32 composite the bf16 op is
/// tested against (`round(a) · round(b)` in f32 is what a bf16×bf16→f32 gemm computes, up to
/// summation order).
pub fn round_to_bf16(x: &Tensor) -> Result<Tensor> {
    x.to_dtype(candle_core::DType::BF16)?
        .to_dtype(candle_core::DType::F32)
}

/// Set MKL up for sharing the cores with candle's rayon pool (a no-op without the `mkl`
/// feature): `threads` (storm's `--threads`) caps its gemms' OpenMP threads, and its workers
/// stop spinning right after each gemm (see `configure_once`). The bf16 op calls this itself
/// with `None` before its first gemm; the CLI calls it at start-up.
pub fn configure_blas(threads: Option<usize>) {
    #[cfg(feature = "mkl")]
    {
        bf16::configure_once();
        if let Some(n) = threads {
            bf16::set_threads(n);
        }
    }
    #[cfg(not(feature = "mkl"))]
    let _ = threads;
}

#[cfg(feature = "mkl")]
pub use bf16::Bf16Matmul;

#[cfg(feature = "mkl")]
mod bf16 {
    use candle_core::backend::BackendStorage;
    use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
    use std::os::raw::c_int;

    use super::round_slice_to_bf16;

    const CBLAS_ROW_MAJOR: c_int = 101;
    const CBLAS_NO_TRANS: c_int = 111;
    const CBLAS_TRANS: c_int = 112;

    extern "C" {
        // mkl_cblas.h; MKL_INT is i32 in the LP64 interface that vendor/intel-mkl-src links.
        fn cblas_gemm_bf16bf16f32(
            layout: c_int,
            transa: c_int,
            transb: c_int,
            m: c_int,
            n: c_int,
            k: c_int,
            alpha: f32,
            a: *const u16,
            lda: c_int,
            b: *const u16,
            ldb: c_int,
            beta: f32,
            c: *mut f32,
            ldc: c_int,
        );
        fn MKL_Set_Num_Threads(n: c_int);
        // libiomp5: how long (ms) OpenMP workers spin after a parallel region before sleeping.
        fn kmp_set_blocktime(ms: c_int);
    }

    pub fn set_threads(n: usize) {
        // SAFETY: plain setter of MKL's global thread count.
        unsafe { MKL_Set_Num_Threads(n.max(1) as c_int) }
    }

    /// Once per process, before the first gemm: OpenMP's workers otherwise spin 200 ms after
    /// every gemm, taking the cores from the rayon pool that runs candle's elementwise ops in
    /// between (on 2 cores that doubles the non-gemm time). `KMP_BLOCKTIME` set by the user wins.
    pub fn configure_once() {
        static DONE: std::sync::Once = std::sync::Once::new();
        DONE.call_once(|| {
            if std::env::var_os("KMP_BLOCKTIME").is_none() {
                // SAFETY: plain setter of the calling thread's OpenMP spin time.
                unsafe { kmp_set_blocktime(0) }
            }
        });
    }

    /// The bf16 matmul as a candle op (see the module docs). Inputs are f32 and already
    /// broadcast to the same batch dimensions (stride-0 views, not copies).
    #[derive(Debug, Clone, Copy)]
    pub struct Bf16Matmul;

    pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let (l_shape, r_shape) = broadcast_shapes(a.dims(), b.dims())?;
        // A rank-2 right operand under a contiguous left one: fold the left's batch into its rows,
        // one large gemm (a linear layer over (B, N, in) tokens) instead of B small ones.
        if b.rank() == 2 && a.rank() > 2 && a.is_contiguous() {
            let dims = a.dims();
            let (m, k) = (dims[dims.len() - 2], dims[dims.len() - 1]);
            let batch: usize = dims[..dims.len() - 2].iter().product();
            let mut out = dims.to_vec();
            out.pop();
            out.push(b.dim(1)?);
            return a
                .reshape((batch * m, k))?
                .apply_op2(b, Bf16Matmul)?
                .reshape(out);
        }
        let a = if l_shape != *a.shape() {
            a.broadcast_as(l_shape)?
        } else {
            a.clone()
        };
        let b = if r_shape != *b.shape() {
            b.broadcast_as(r_shape)?
        } else {
            b.clone()
        };
        a.apply_op2(&b, Bf16Matmul)
    }

    /// The shapes both operands broadcast to: batch dimensions broadcast as numpy does (the
    /// shorter rank padded with leading 1s), the matrix dimensions kept.
    fn broadcast_shapes(a: &[usize], b: &[usize]) -> Result<(Shape, Shape)> {
        if a.len() < 2 || b.len() < 2 || a[a.len() - 1] != b[b.len() - 2] {
            bail!("matmul: shapes {a:?} and {b:?} do not multiply as (…, m, k)·(…, k, n)")
        }
        let (ba, bb) = (&a[..a.len() - 2], &b[..b.len() - 2]);
        let r = ba.len().max(bb.len());
        let mut batch = vec![0; r];
        for (i, slot) in batch.iter_mut().enumerate() {
            let x = if i + ba.len() >= r {
                ba[i + ba.len() - r]
            } else {
                1
            };
            let y = if i + bb.len() >= r {
                bb[i + bb.len() - r]
            } else {
                1
            };
            *slot = match (x, y) {
                (x, y) if x == y => x,
                (1, y) => y,
                (x, 1) => x,
                _ => bail!("matmul: batch dimensions of {a:?} and {b:?} do not broadcast"),
            };
        }
        let with = |m: &[usize]| {
            let mut d = batch.clone();
            d.extend_from_slice(&m[m.len() - 2..]);
            Shape::from(d)
        };
        Ok((with(a), with(b)))
    }

    /// One operand of the gemm: its bf16 copy, MKL's transpose flag and leading dimension, and
    /// where each batch's matrix starts in the copy.
    struct Operand {
        bits: Vec<u16>,
        trans: c_int,
        ld: usize,
        offsets: Vec<usize>,
    }

    /// Round the part of `data` that `layout` (`(…, rows, cols)`) addresses to bf16, once. A row-
    /// or column-major matrix (any batch strides, broadcast included) keeps its layout and gets a
    /// transpose flag; anything else (or a view addressing a small part of a large buffer) is
    /// gathered into a contiguous copy.
    fn operand(data: &[f32], layout: &Layout) -> Operand {
        let dims = layout.dims();
        let stride = layout.stride();
        let r = dims.len();
        let (rows, cols) = (dims[r - 2], dims[r - 1]);
        let (rs, cs) = (stride[r - 2], stride[r - 1]);
        let batch_dims = &dims[..r - 2];
        let batch_strides = &stride[..r - 2];
        let n_batch: usize = batch_dims.iter().product();
        let mut offsets = Vec::with_capacity(n_batch);
        let mut idx = vec![0usize; batch_dims.len()];
        for _ in 0..n_batch {
            offsets.push(idx.iter().zip(batch_strides).map(|(i, s)| i * s).sum());
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < batch_dims[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        let flag = if cs == 1 && (rs >= cols || rows == 1) {
            Some((CBLAS_NO_TRANS, rs.max(cols)))
        } else if rs == 1 && (cs >= rows || cols == 1) {
            Some((CBLAS_TRANS, cs.max(rows)))
        } else {
            None
        };
        let last = (rows - 1) * rs + (cols - 1) * cs;
        let span = offsets.iter().max().copied().unwrap_or(0) + last + 1;
        let start = layout.start_offset();
        match flag {
            Some((trans, ld)) if span <= 2 * n_batch * rows * cols => {
                let mut bits = vec![0u16; span];
                round_slice_to_bf16(&data[start..start + span], &mut bits);
                Operand {
                    bits,
                    trans,
                    ld,
                    offsets,
                }
            }
            _ => {
                let mut bits = Vec::with_capacity(n_batch * rows * cols);
                for &o in &offsets {
                    for i in 0..rows {
                        for j in 0..cols {
                            bits.push(super::f32_to_bf16_bits(data[start + o + i * rs + j * cs]));
                        }
                    }
                }
                let offsets = (0..n_batch).map(|b| b * rows * cols).collect();
                Operand {
                    bits,
                    trans: CBLAS_NO_TRANS,
                    ld: cols,
                    offsets,
                }
            }
        }
    }

    impl CustomOp2 for Bf16Matmul {
        fn name(&self) -> &'static str {
            "bf16-matmul"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            let (CpuStorage::F32(a), CpuStorage::F32(b)) = (s1, s2) else {
                bail!(
                    "bf16-matmul takes f32 tensors, got {:?} and {:?}",
                    s1.dtype(),
                    s2.dtype()
                )
            };
            let (da, db) = (l1.dims(), l2.dims());
            let r = da.len();
            if r < 2 || db.len() != r || da[..r - 2] != db[..r - 2] || da[r - 1] != db[r - 2] {
                bail!(
                    "bf16-matmul: shapes {da:?} and {db:?} do not multiply as (…, m, k)·(…, k, n)"
                )
            }
            let (m, k, n) = (da[r - 2], da[r - 1], db[r - 1]);
            let n_batch: usize = da[..r - 2].iter().product();
            let mut c = vec![0f32; n_batch * m * n];
            let mut out_dims = da[..r - 2].to_vec();
            out_dims.extend([m, n]);
            if m * n == 0 || k == 0 {
                return Ok((CpuStorage::F32(c), Shape::from(out_dims)));
            }
            if [m, n, k].iter().any(|&d| d > c_int::MAX as usize) {
                bail!("bf16-matmul: a dimension of {da:?}·{db:?} exceeds MKL's 32-bit index")
            }
            configure_once();
            let oa = operand(a, l1);
            let ob = operand(b, l2);
            for i in 0..n_batch {
                // SAFETY: each operand's copy holds its matrix at `offsets[i]` with the given
                // leading dimension and transpose (built by `operand` from the layout), and `c`
                // holds n_batch dense m×n matrices.
                unsafe {
                    cblas_gemm_bf16bf16f32(
                        CBLAS_ROW_MAJOR,
                        oa.trans,
                        ob.trans,
                        m as c_int,
                        n as c_int,
                        k as c_int,
                        1.0,
                        oa.bits.as_ptr().add(oa.offsets[i]),
                        oa.ld as c_int,
                        ob.bits.as_ptr().add(ob.offsets[i]),
                        ob.ld as c_int,
                        0.0,
                        c.as_mut_ptr().add(i * m * n),
                        n as c_int,
                    )
                }
            }
            Ok((CpuStorage::F32(c), Shape::from(out_dims)))
        }

        fn bwd(
            &self,
            a: &Tensor,
            b: &Tensor,
            _res: &Tensor,
            grad: &Tensor,
        ) -> Result<(Option<Tensor>, Option<Tensor>)> {
            // Transposes are views; the op reads them as transpose flags.
            let da = grad.apply_op2(&b.t()?, Bf16Matmul)?;
            let db = a.t()?.apply_op2(grad, Bf16Matmul)?;
            Ok((Some(da), Some(db)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_matches_half_round_to_nearest_even() {
        let mut xs = vec![
            0.0f32,
            -0.0,
            1.0,
            f32::MAX,
            f32::MIN_POSITIVE,
            1e-40,
            f32::INFINITY,
            f32::NEG_INFINITY,
            // ties: exactly halfway between two bf16 values, to even either way
            f32::from_bits(0x3f80_8000),
            f32::from_bits(0x3f81_8000),
            f32::from_bits(0x3f80_8001),
            f32::from_bits(0x3f80_7fff),
        ];
        let mut s = 0x1234_5678u32;
        for _ in 0..10_000 {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            xs.push(f32::from_bits(s));
        }
        for &x in &xs {
            let ours = f32_to_bf16_bits(x);
            let theirs = half::bf16::from_f32(x);
            if x.is_nan() {
                assert!(half::bf16::from_bits(ours).is_nan(), "{x:?}");
            } else {
                assert_eq!(ours, theirs.to_bits(), "{x:?} ({:#x})", x.to_bits());
            }
        }
        // Ties go to the even mantissa: 1 + 2^-8 → 1, 1 + 3·2^-8 → 1 + 2^-6.
        assert_eq!(f32_to_bf16_bits(f32::from_bits(0x3f80_8000)), 0x3f80);
        assert_eq!(f32_to_bf16_bits(f32::from_bits(0x3f81_8000)), 0x3f82);
    }

    #[test]
    fn f32_path_is_candles_broadcast_matmul() -> Result<()> {
        let dev = candle_core::Device::Cpu;
        let a = Tensor::randn(0f32, 1.0, (2, 3, 4, 5), &dev)?;
        let b = Tensor::randn(0f32, 1.0, (5, 6), &dev)?;
        let ours = matmul(&a, &b)?;
        let theirs = a.broadcast_matmul(&b)?;
        let diff = (ours - theirs)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(diff, 0.0);
        Ok(())
    }
}
