//! Keep freed memory in the process instead of handing it back to the kernel at once.
//!
//! glibc's malloc serves large blocks (above a threshold that starts at 128 KiB and never passes
//! 32 MiB) with their own `mmap`, and `free` unmaps them again. A training step allocates and frees
//! tensors of tens to hundreds of MiB (candle's im2col buffers, activations and their gradients at
//! batch 8), so every step faults its pages in afresh and every unmap flushes the other cores' TLBs.
//! Serving every block from the heap (`M_MMAP_MAX` 0) and trimming the heap's top only past 2 GiB of
//! free space makes freed blocks reusable for the next step; the resident size then stays near its
//! high-water mark, which a long-running server or trainer reaches after its first batches anyway.
//! Threads keep their own arenas for small blocks; a block too large for one falls back to the main
//! heap, as glibc does when an arena cannot grow. Measured on the development machine (6 steps of
//! batch 8 of `models/drama-mini.json`, nothing else running): glibc's defaults 2.17-2.28 samples/s
//! with 8.6-9.4 s of system time, these settings 2.60-2.69 samples/s with 2.9-3.2 s.
//!
//! A user who sets `GLIBC_TUNABLES` with a `glibc.malloc.` entry keeps their own settings. Other C
//! libraries (musl) and other systems are left alone.

/// Apply the settings once, at start-up, before the worker threads exist. Returns whether they were
/// applied (false where the platform has no such knobs or the user chose their own).
pub fn keep_freed_memory() -> bool {
    if std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("glibc.malloc.")) {
        return false;
    }
    imp::apply()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod imp {
    /// No block gets its own mapping.
    const MMAP_MAX: libc::c_int = 0;
    /// Trim the heap's top only past this much free space (the largest value `mallopt` takes).
    const TRIM_THRESHOLD: libc::c_int = libc::c_int::MAX;

    pub(super) fn apply() -> bool {
        // SAFETY: `mallopt` only changes two integer parameters of glibc's allocator; it takes the
        // allocator's own lock, touches no memory of ours, and is documented as callable at any time.
        // Both values are within the documented ranges, so each call returns 1 on success.
        let mmap = unsafe { libc::mallopt(libc::M_MMAP_MAX, MMAP_MAX) };
        // SAFETY: as above.
        let trim = unsafe { libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) };
        mmap == 1 && trim == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod imp {
    pub(super) fn apply() -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    /// The settings are accepted by this platform's allocator (on glibc both calls return 1), and
    /// large blocks still allocate and free correctly afterwards.
    #[test]
    fn settings_apply_and_large_blocks_still_work() {
        let applied = super::imp::apply();
        assert_eq!(applied, cfg!(all(target_os = "linux", target_env = "gnu")));
        let blocks: Vec<Vec<u8>> = [1usize << 20, 24 << 20, 300 << 20].iter().map(|&len| vec![7u8; len]).collect();
        assert!(blocks.iter().all(|v| v.iter().all(|&b| b == 7)));
        drop(blocks);
        let again = vec![3u8; 300 << 20];
        assert!(again.iter().all(|&b| b == 3));
    }
}
