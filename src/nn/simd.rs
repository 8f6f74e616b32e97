//! Row loops of the fused kernels written so that the compiler vectorises them: sums and dots
//! with eight independent accumulators, a branch-free `exp`, and the softmax of one row.
//!
//! The crate is built for the baseline x86-64 (SSE2) so that one binary runs anywhere; each
//! public function here also has an AVX2 + FMA copy of the same Rust code, picked at run time.
//! Both copies do the same IEEE operations in the same order (Rust never fuses a multiply and an
//! add on its own), so the result is the same bits on either: wider registers, not other maths.

/// Whether this CPU runs the AVX2 copies (detected once; `is_x86_feature_detected!` caches).
#[cfg(target_arch = "x86_64")]
#[inline]
fn avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// Define `pub fn $name` as `$body`, with an AVX2 copy dispatched at run time.
macro_rules! multiversion {
    ($(#[$m:meta])* pub fn $name:ident($($a:ident: $t:ty),*) $(-> $r:ty)? $body:block) => {
        $(#[$m])*
        pub fn $name($($a: $t),*) $(-> $r)? {
            #[inline(always)]
            fn generic($($a: $t),*) $(-> $r)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn wide($($a: $t),*) $(-> $r)? {
                generic($($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            if avx2() {
                // SAFETY: the CPU has AVX2 and FMA (checked just above).
                return unsafe { wide($($a),*) };
            }
            generic($($a),*)
        }
    };
}

/// `eˣ` in f32 (Cephes' `expf`: `x = n·ln2 + r`, a degree-6 polynomial in r, `2ⁿ` built in the
/// exponent bits), within 2 ulp of the correctly rounded value on `[−87, 88]`, written without
/// branches so that loops over it vectorise. Below −87 it returns 0 (the exact value is a
/// denormal under 1.7e-38), above 88 it saturates at e⁸⁸; NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2²³: adding it rounds to an integer
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let xc = x.clamp(-87.0, 88.0);
    let t = xc * LOG2E + MAGIC;
    let n = t - MAGIC;
    // t's low mantissa bits hold n in two's complement.
    let ni = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_2e-4;
    p = p * r + 1.398_2e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let y = p * (r * r) + r + 1.0;
    let two_n = f32::from_bits(((ni + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        y * two_n
    }
}

/// `erfc(z)` for `z ≥ 0` (Numerical Recipes' `erfcc`: `t·exp(−z² + P(t))`, `t = 1/(1 + z/2)`),
/// relative error under 1.2e-7 in exact arithmetic at every z, the far tail included.
#[inline(always)]
fn erfc_nonneg(z: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = 0.170_872_77;
    p = p * t - 0.822_152_23;
    p = p * t + 1.488_515_9;
    p = p * t - 1.135_203_98;
    p = p * t + 0.278_868_07;
    p = p * t - 0.186_288_06;
    p = p * t + 0.096_784_18;
    p = p * t + 0.374_091_96;
    p = p * t + 1.000_023_7;
    p = p * t - 1.265_512_2;
    t * exp(-z * z + p)
}

/// The standard normal CDF `Φ(x) = erfc(−x/√2) / 2`, branch-free (GELU is `x·Φ(x)`); the lower
/// tail keeps its relative accuracy (it is the erfc itself, not `1 − erf`).
#[inline(always)]
pub fn normal_cdf(x: f32) -> f32 {
    let u = x * std::f32::consts::FRAC_1_SQRT_2;
    let c = 0.5 * erfc_nonneg(u.abs());
    if u >= 0.0 {
        1.0 - c
    } else {
        c
    }
}

/// `out[i] = f(x[i])`, the loop compiled for AVX2 as well (see the module docs); `f` should be
/// branch-free to vectorise.
#[inline(always)]
pub fn map(x: &[f32], out: &mut [f32], f: impl Fn(f32) -> f32) {
    #[inline(always)]
    fn generic(x: &[f32], out: &mut [f32], f: impl Fn(f32) -> f32) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = f(v);
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn wide(x: &[f32], out: &mut [f32], f: impl Fn(f32) -> f32) {
        generic(x, out, f)
    }
    #[cfg(target_arch = "x86_64")]
    if avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        return unsafe { wide(x, out, f) };
    }
    generic(x, out, f)
}

/// `out[i] = f(x[i], y[i])`, as [`map`].
#[inline(always)]
pub fn map2(x: &[f32], y: &[f32], out: &mut [f32], f: impl Fn(f32, f32) -> f32) {
    #[inline(always)]
    fn generic(x: &[f32], y: &[f32], out: &mut [f32], f: impl Fn(f32, f32) -> f32) {
        for ((o, &a), &b) in out.iter_mut().zip(x).zip(y) {
            *o = f(a, b);
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn wide(x: &[f32], y: &[f32], out: &mut [f32], f: impl Fn(f32, f32) -> f32) {
        generic(x, y, out, f)
    }
    #[cfg(target_arch = "x86_64")]
    if avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        return unsafe { wide(x, y, out, f) };
    }
    generic(x, y, out, f)
}

multiversion! {
    /// `Σ xᵢ` with eight independent accumulators, which the compiler keeps in one SIMD register
    /// (a single running sum is a serial dependency chain it may not reorder), summed in a fixed
    /// order.
    pub fn sum(xs: &[f32]) -> f32 {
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
}

multiversion! {
    /// `Σ aᵢ bᵢ` with the same eight-lane accumulation as [`sum`].
    pub fn dot(a: &[f32], b: &[f32]) -> f32 {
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
}

multiversion! {
    /// Softmax of one contiguous row in place: `exp(x − max) / Σ exp(x − max)`.
    pub fn softmax_row(row: &mut [f32]) {
        let mut mx = [f32::NEG_INFINITY; 8];
        let mut chunks = row.chunks_exact(8);
        for c in &mut chunks {
            for i in 0..8 {
                mx[i] = mx[i].max(c[i]);
            }
        }
        let m = chunks
            .remainder()
            .iter()
            .chain(&mx)
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        let mut acc = [0f32; 8];
        let mut chunks = row.chunks_exact_mut(8);
        for c in &mut chunks {
            for i in 0..8 {
                let e = exp(c[i] - m);
                c[i] = e;
                acc[i] += e;
            }
        }
        let mut tail = 0f32;
        for v in chunks.into_remainder() {
            *v = exp(*v - m);
            tail += *v;
        }
        let r = 1.0 / (acc.iter().sum::<f32>() + tail);
        row.iter_mut().for_each(|v| *v *= r);
    }
}
