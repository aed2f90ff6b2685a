//! CRC-16/ARC, the checksum of the NDI Combined API (ndi-protocol.md §1.4).
//!
//! Reflected polynomial 0x8005 (0xA001), init 0, no final XOR. Commands and ASCII replies carry it as
//! 4 upper-case hex digits, binary replies as a little-endian `u16`.

use crc::{CRC_16_ARC, Crc, Table};

/// Slice-by-16 tables: the whole-reply checks (the reply framer's and the decoders') read 16 bytes
/// per step.
static ARC: Crc<u16, Table<16>> = Crc::<u16, Table<16>>::new(&CRC_16_ARC);

/// CRC-16/ARC of `data`.
///
/// ```
/// assert_eq!(emcal_ndi::crc16(b"INIT:"), 0xE3A5);
/// ```
pub const fn crc16(data: &[u8]) -> u16 {
    ARC.checksum(data)
}

/// `text`, its CRC as 4 upper-case hex digits, and CR, as a fixed array of `N = text.len() + 5`
/// bytes, computable at compile time (the fixed commands and replies: [`crate::codec::okay::OKAY_BYTES`],
/// [`crate::command::SOFT_RESET`], ...). With a smaller `N` the text is cut to `N - 5` bytes (the
/// CRC covers what is kept); with a larger one the array ends in zeros.
///
/// ```
/// const OKAY: [u8; 9] = emcal_ndi::crc::with_crc(b"OKAY");
/// assert_eq!(&OKAY, b"OKAYA896\r");
/// ```
pub const fn with_crc<const N: usize>(text: &[u8]) -> [u8; N] {
    const HEX: &[u8; 16] = b"0123456789ABCDEF";
    let mut out = [0u8; N];
    let keep = if text.len() + 5 <= N {
        text.len()
    } else {
        N.saturating_sub(5)
    };
    let mut i = 0;
    while i < keep {
        out[i] = text[i];
        i += 1;
    }
    let (kept, _) = text.split_at(keep);
    let crc = crc16(kept);
    let mut d = 0;
    while d < 4 && keep + d < N {
        out[keep + d] = HEX[((crc >> (12 - 4 * d)) & 0xF) as usize];
        d += 1;
    }
    if keep + 4 < N {
        out[keep + 4] = b'\r';
    }
    out
}

/// The CRC-16/ARC register after feeding byte `i` to a zero register, for [`Crc16`]'s byte-at-a-time
/// update (reflected polynomial 0xA001).
const BYTE_TABLE: [u16; 256] = {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u16;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xA001
            } else {
                c >> 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
};

/// A running CRC-16/ARC: feed data in pieces, read the value at any time. `Copy`, no allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Crc16 {
    value: u16,
}

impl Crc16 {
    /// A fresh state (init 0).
    pub const fn new() -> Self {
        Self { value: 0 }
    }

    /// Feed `data` (from 16 bytes on by the slice-by-16 tables of [`crc16`]).
    #[inline]
    pub fn update(&mut self, data: &[u8]) {
        if data.len() < 16 {
            for &b in data {
                self.update_byte(b);
            }
        } else {
            // Slice-by-16 from the running value: the crate reflects a custom initial value of a
            // reflected algorithm, so the register goes in reflected to come out as it is.
            let mut d = ARC.digest_with_initial(self.value.reverse_bits());
            d.update(data);
            self.value = d.finalize();
        }
    }

    /// Feed one byte: one lookup in [`BYTE_TABLE`] (the register of a reflected CRC with no
    /// final XOR is its output). The pose rewriter feeds every byte of a held reply twice (as it
    /// came and as rewritten), so this is on the proxy's per-reply path.
    #[inline]
    pub fn update_byte(&mut self, byte: u8) {
        let index = (self.value ^ u16::from(byte)) & 0xFF;
        self.value = (self.value >> 8) ^ BYTE_TABLE[usize::from(index)];
    }

    /// The CRC of everything fed so far (the state is kept).
    pub const fn value(&self) -> u16 {
        self.value
    }

    /// The CRC of everything fed so far, consuming the state.
    pub const fn finish(self) -> u16 {
        self.value
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The table-free bitwise form quoted in ndi-protocol.md §1.4.
    fn bitwise(data: &[u8]) -> u16 {
        let mut crc: u16 = 0;
        for &b in data {
            crc ^= u16::from(b);
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xA001
                } else {
                    crc >> 1
                };
            }
        }
        crc
    }

    #[test]
    fn worked_vectors() {
        let vectors: &[(&[u8], u16)] = &[
            (b"123456789", 0xBB3D),
            (b"INIT:", 0xE3A5),
            (b"BX:0801", 0x00EC),
            (b"TX:0801", 0xC19B),
            (b"COMM:50000", 0x0048),
            (b"PHSR:02", 0xE17E),
            (b"TSTART:", 0x5423),
            (b"TSTOP:", 0x2C14),
            (b"VER:0", 0x65EE),
            (b"GETINFO:Features.Firmware.Version", 0x0492),
            (b"OKAY", 0xA896),
            (b"RESET", 0xBE6F),
            (b"00", 0x1414),
            (b"010A001", 0xC1B5),
            (b"040A01F0B01F0C01F0D01F", 0x2DDB),
            (b"D.001.004", 0x50D4),
            (b"1", 0xD4C1),
            (b"006", 0x1994),
            (b"ERROR01", 0x6BC2),
            (b"ERROR0C", 0x4E42),
            (&[0xC4, 0xA5, 0x57, 0x00], 0x2313),
        ];
        for &(data, want) in vectors {
            assert_eq!(crc16(data), want, "{:?}", String::from_utf8_lossy(data));
            assert_eq!(bitwise(data), want);
        }
    }

    #[test]
    fn running_matches_one_shot() {
        let mut c = Crc16::new();
        c.update(b"GETINFO:");
        c.update_byte(b'F');
        c.update(b"eatures.Firmware.Version");
        assert_eq!(c.value(), 0x0492);
        assert_eq!(c.finish(), 0x0492);
    }

    proptest! {
        #[test]
        fn matches_bitwise(data in proptest::collection::vec(any::<u8>(), 0..200), split in 0usize..200) {
            prop_assert_eq!(crc16(&data), bitwise(&data));
            let split = split.min(data.len());
            let mut c = Crc16::new();
            c.update(&data[..split]);
            c.update(&data[split..]);
            prop_assert_eq!(c.value(), bitwise(&data));
        }

        /// The byte-at-a-time update (the rewriter's) equals the bitwise form for any split.
        #[test]
        fn bytewise_matches_bitwise(data in proptest::collection::vec(any::<u8>(), 0..200)) {
            let mut c = Crc16::new();
            for &b in &data {
                c.update_byte(b);
            }
            prop_assert_eq!(c.value(), bitwise(&data));
        }

        /// Residue: data followed by its own CRC, little-endian, has CRC 0.
        #[test]
        fn residue_is_zero(data in proptest::collection::vec(any::<u8>(), 0..200)) {
            let mut all = data.clone();
            all.extend_from_slice(&crc16(&data).to_le_bytes());
            prop_assert_eq!(crc16(&all), 0);
        }

        /// Linearity over equal-length messages (init 0, no XOR out): CRC(a) ^ CRC(b) = CRC(a ^ b).
        /// This is what the pose rewriter's rule `crc_out = crc_in ^ CRC(in) ^ CRC(out)` relies on.
        #[test]
        fn linear_over_equal_lengths(pairs in proptest::collection::vec(any::<(u8, u8)>(), 0..200)) {
            let a: Vec<u8> = pairs.iter().map(|p| p.0).collect();
            let b: Vec<u8> = pairs.iter().map(|p| p.1).collect();
            let x: Vec<u8> = pairs.iter().map(|p| p.0 ^ p.1).collect();
            prop_assert_eq!(crc16(&a) ^ crc16(&b), crc16(&x));
            // Hence a wrong CRC stays exactly as wrong after the rule, and a right one stays right.
            let wrong = crc16(&a) ^ 0x1234;
            prop_assert_eq!((wrong ^ crc16(&a) ^ crc16(&b)) ^ crc16(&b), 0x1234);
        }
    }
}
