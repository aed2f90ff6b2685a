//! CRC-64 as OpenIGTLink defines it: the ECMA-182 polynomial, computed over the message body.
//!
//! Polynomial 0x42F0E1EBA9EA3693, most significant bit first (no reflection), initial value 0, no
//! final XOR; the header carries it as a big-endian `u64`. This is the catalogue's CRC-64/ECMA-182
//! (check value `0x6C40DF5F0B497347` over `"123456789"`), the checksum the reference library
//! computes with an initial value of 0.

use crc::{CRC_64_ECMA_182, Crc, Table};

// Slice-by-16 tables (32 KiB): a 48-byte TRANSFORM body in ~23 ns instead of ~140 ns with one
// table (benches/igtl.rs, `igtl/crc64-48B`).
static ECMA: Crc<u64, Table<16>> = Crc::<u64, Table<16>>::new(&CRC_64_ECMA_182);

/// CRC-64/ECMA-182 of `data`.
///
/// ```
/// assert_eq!(emcal_igtl::crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
/// assert_eq!(emcal_igtl::crc64(b""), 0);
/// ```
pub fn crc64(data: &[u8]) -> u64 {
    ECMA.checksum(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The definition written out bit by bit: shift each message bit into the register from the
    /// top, XOR the polynomial when a 1 falls out.
    fn bitwise(data: &[u8]) -> u64 {
        const POLY: u64 = 0x42F0_E1EB_A9EA_3693;
        let mut crc: u64 = 0;
        for &b in data {
            crc ^= u64::from(b) << 56;
            for _ in 0..8 {
                crc = if crc & (1 << 63) != 0 {
                    (crc << 1) ^ POLY
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn check_value() {
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(bitwise(b"123456789"), 0x6C40_DF5F_0B49_7347);
        // One set bit gives the polynomial itself after 64 further zero bits.
        assert_eq!(crc64(&[0, 0, 0, 0, 0, 0, 0, 1]), 0x42F0_E1EB_A9EA_3693);
    }

    proptest! {
        #[test]
        fn matches_bitwise(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            prop_assert_eq!(crc64(&data), bitwise(&data));
        }

        /// Residue: data followed by its own CRC, big-endian, has CRC 0 (init 0, no XOR out).
        #[test]
        fn residue_is_zero(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            let mut all = data.clone();
            all.extend_from_slice(&crc64(&data).to_be_bytes());
            prop_assert_eq!(crc64(&all), 0);
        }
    }
}
