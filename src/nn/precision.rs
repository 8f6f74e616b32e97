//! Matmul precision, chosen as PyTorch's autocast chooses it: `f32` everywhere (the default, and
//! what every parity test uses), or `bf16`: the operands of each matmul rounded to bfloat16
//! (round-to-nearest-even, as torch's cast does) with f32 accumulation, everything else — master
//! weights, optimiser state, reductions, softmax, norms — in f32.
//!
//! The choice is process-wide (`set_default`, what the CLI's `--precision` sets) with a
//! per-thread override (`Autocast`, what a library entry point with its own config uses, and
//! what tests use so that parallel tests do not see each other's choice). Only
//! [`super::matmul::matmul`] reads it.

use std::cell::Cell;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// The precision of matmul operands.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Full f32 (the default).
    #[default]
    F32,
    /// bf16 operands, f32 accumulation (needs the `mkl` build and a CPU with AMX-BF16 or
    /// AVX-512-BF16; otherwise [`resolve`] falls back to f32 and says why).
    Bf16,
}

impl Precision {
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            other => Err(format!(
                "unknown precision {other:?} (expected f32 or bf16)"
            )),
        }
    }
}

/// Set (to anything but `0`) to run bf16 matmuls on a CPU without AMX-BF16 / AVX-512-BF16: MKL
/// then emulates them, with the same results and slower than f32 (for testing the bf16 path
/// on such machines, and for measuring what it costs there).
pub const FORCE_BF16_ENV: &str = "STORM_FORCE_BF16";

/// Why bf16 matmuls cannot run in this process, or `None` when they can: the build lacks the
/// `mkl` feature, or the CPU has neither AMX-BF16 nor AVX-512-BF16 (MKL would then emulate bf16
/// at a fraction of f32's speed, which defeats the purpose) and `STORM_FORCE_BF16` is not set.
/// Decided once per process.
pub fn bf16_unavailable() -> Option<&'static str> {
    static WHY: OnceLock<Option<&'static str>> = OnceLock::new();
    *WHY.get_or_init(|| {
        let force = std::env::var_os(FORCE_BF16_ENV).is_some_and(|v| v != "0");
        bf16_support(cfg!(feature = "mkl"), cpu_has_bf16_gemm(), force)
    })
}

/// The rule behind [`bf16_unavailable`], as a pure function of the build, the CPU and the
/// override.
pub fn bf16_support(mkl_build: bool, cpu_has_bf16: bool, force: bool) -> Option<&'static str> {
    if !mkl_build {
        return Some(
            "this build has no `mkl` feature (run scripts/setup-mkl.sh, build with --features mkl)",
        );
    }
    if !cpu_has_bf16 && !force {
        return Some(
            "this CPU has neither AMX-BF16 nor AVX-512-BF16 (STORM_FORCE_BF16=1 runs MKL's slower emulation)",
        );
    }
    None
}

/// CPUID: AMX-BF16 is leaf 7 sub-leaf 0, EDX bit 22; AVX512_BF16 is leaf 7 sub-leaf 1, EAX bit 5.
/// The OS must also save the AVX-512 state (what `is_x86_feature_detected!("avx512f")` checks);
/// MKL asks Linux for the AMX tile state itself.
#[cfg(target_arch = "x86_64")]
#[allow(unused_unsafe)] // safe to call since Rust 1.87; the crate supports 1.85
pub fn cpu_has_bf16_gemm() -> bool {
    use std::arch::x86_64::__cpuid_count;
    if !std::is_x86_feature_detected!("avx512f") {
        return false;
    }
    // SAFETY: cpuid is available on every x86_64 CPU; leaf 7 exists when the max leaf allows.
    let max_leaf = unsafe { __cpuid_count(0, 0) }.eax;
    if max_leaf < 7 {
        return false;
    }
    let l70 = unsafe { __cpuid_count(7, 0) };
    let l71 = unsafe { __cpuid_count(7, 1) };
    let amx_bf16 = l70.edx & (1 << 22) != 0;
    let avx512_bf16 = l71.eax & (1 << 5) != 0;
    amx_bf16 || avx512_bf16
}

#[cfg(not(target_arch = "x86_64"))]
pub fn cpu_has_bf16_gemm() -> bool {
    false
}

/// The precision that will actually run for `requested`, and the one-line reason when bf16 was
/// asked for and cannot run (the caller prints it: a fallback, not an error, so a config written
/// for an AMX machine still runs elsewhere, just slower, and says so).
pub fn resolve(requested: Precision) -> (Precision, Option<String>) {
    match (requested, bf16_unavailable()) {
        (Precision::Bf16, Some(why)) => (
            Precision::F32,
            Some(format!(
                "warning: precision bf16 asked for, running f32: {why}"
            )),
        ),
        (p, _) => (p, None),
    }
}

/// [`resolve`], printing the warning to stderr.
pub fn resolve_warn(requested: Precision) -> Precision {
    let (p, warning) = resolve(requested);
    if let Some(w) = warning {
        eprintln!("{w}");
    }
    p
}

const F32: u8 = 0;
const BF16: u8 = 1;
static DEFAULT: AtomicU8 = AtomicU8::new(F32);

thread_local! {
    static SCOPED: Cell<Option<Precision>> = const { Cell::new(None) };
}

fn encode(p: Precision) -> u8 {
    match p {
        Precision::F32 => F32,
        Precision::Bf16 => BF16,
    }
}

/// Set the process-wide precision (after [`resolve`]: an unavailable bf16 is stored as f32).
pub fn set_default(p: Precision) {
    DEFAULT.store(encode(resolve(p).0), Ordering::Relaxed);
}

/// The precision matmuls on this thread use now.
pub fn current() -> Precision {
    SCOPED.with(|s| s.get()).unwrap_or_else(|| {
        if DEFAULT.load(Ordering::Relaxed) == BF16 {
            Precision::Bf16
        } else {
            Precision::F32
        }
    })
}

/// A per-thread precision for as long as the guard lives (then the previous one returns), like
/// `torch.autocast` as a context manager. An unavailable bf16 becomes f32 (see [`resolve`]).
#[must_use = "the precision applies only while the guard lives"]
pub struct Autocast {
    previous: Option<Precision>,
}

impl Autocast {
    pub fn new(p: Precision) -> Self {
        let p = resolve(p).0;
        let previous = SCOPED.with(|s| s.replace(Some(p)));
        Autocast { previous }
    }
}

impl Drop for Autocast {
    fn drop(&mut self) {
        SCOPED.with(|s| s.set(self.previous));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_both_names() {
        for p in [Precision::F32, Precision::Bf16] {
            assert_eq!(p.as_str().parse::<Precision>().unwrap(), p);
        }
        assert!("fp16".parse::<Precision>().unwrap_err().contains("fp16"));
    }

    #[test]
    fn autocast_scopes_nest_and_restore() {
        assert_eq!(current(), Precision::F32);
        {
            let _a = Autocast::new(Precision::Bf16);
            let expect = resolve(Precision::Bf16).0;
            assert_eq!(current(), expect);
            {
                let _b = Autocast::new(Precision::F32);
                assert_eq!(current(), Precision::F32);
            }
            assert_eq!(current(), expect);
        }
        assert_eq!(current(), Precision::F32);
    }

    #[test]
    fn fallback_says_why() {
        let (p, warning) = resolve(Precision::Bf16);
        match bf16_unavailable() {
            Some(why) => {
                assert_eq!(p, Precision::F32);
                assert!(warning.unwrap().contains(why));
            }
            None => assert!(p == Precision::Bf16 && warning.is_none()),
        }
        assert_eq!(resolve(Precision::F32), (Precision::F32, None));
    }
}
