//! Keep freed memory in the process on glibc, so that tensor buffers are reused rather than
//! returned to the kernel and faulted back in, zeroed, page by page on the next op.
//!
//! candle allocates a fresh buffer for every op's output. glibc serves blocks above its mmap
//! threshold (dynamic, at most 32 MiB) with `mmap` and gives them back with `munmap` on free, and
//! trims the heap's free top; either way the next op's buffer starts as untouched pages: a page
//! fault and a kernel `clear_page` per 4 KiB. In `perf` profiles of the stage-1 step and the DINOv2
//! forward that was 11–20 % of the time (docs/performance.md#where-the-time-goes-2026-12-17).

/// Fix glibc's mmap threshold at its maximum (32 MiB on 64-bit; larger blocks still get their
/// own mapping) and raise the trim threshold to 1 GiB. Call once at start-up; a no-op on other
/// platforms.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets allocator parameters; it is safe to call at any time.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        }
    }
}
