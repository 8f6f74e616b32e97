//! FNV-1a, 64-bit: a stable content hash for cache keys and model fingerprints (not for security).

pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// Continue an FNV-1a hash `h` over `bytes` (start from [`FNV_OFFSET`]).
pub fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    // Word-at-a-time would be faster, but weight files hash at several hundred MB/s like this,
    // which is small next to loading them.
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3);
    }
    h
}

#[cfg(test)]
mod tests {
    #[test]
    fn known_vector() {
        // FNV-1a 64 of "a" is 0xaf63dc4c8601ec8c (the reference test suite).
        assert_eq!(super::fnv1a(b"a", super::FNV_OFFSET), 0xaf63_dc4c_8601_ec8c);
    }
}
