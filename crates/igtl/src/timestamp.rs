//! The header's timestamp: an unsigned 32.32 fixed-point number of seconds since the Unix epoch.
//!
//! The upper 32 bits are whole seconds, the lower 32 the fraction of a second in units of 2⁻³²
//! s (about 0.23 ns); 0 means "unused". Conversion from nanoseconds rounds to the nearest unit,
//! and back to the nearest nanosecond, so `from_unix_nanos(n).unix_nanos() == n` for every `n`
//! the field can hold. (The reference library, and pyigtl after it, convert with a bitwise
//! approximation that is off the exact value by up to 36 units one way and 10 ns the other;
//! irrelevant at tracking rates, and bounded in the pyigtl interoperability test.)

use crate::error::{Error, Result};

const NANOS_PER_SEC: u64 = 1_000_000_000;

/// A header timestamp, as the raw 64-bit field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Timestamp(pub u64);

impl Timestamp {
    /// The "unused" timestamp.
    pub const ZERO: Self = Self(0);

    /// From whole seconds and a 2⁻³² s fraction.
    pub const fn from_parts(seconds: u32, fraction: u32) -> Self {
        Self(((seconds as u64) << 32) | fraction as u64)
    }

    /// From nanoseconds since the Unix epoch (e.g. an MCAP `log_time`).
    ///
    /// ```
    /// use emcal_igtl::Timestamp;
    /// let t = Timestamp::from_unix_nanos(1_700_000_000_250_000_000).unwrap();
    /// assert_eq!((t.seconds(), t.fraction()), (1_700_000_000, 1 << 30));
    /// assert_eq!(t.unix_nanos(), 1_700_000_000_250_000_000);
    /// ```
    pub fn from_unix_nanos(unix_nanos: u64) -> Result<Self> {
        let seconds = u32::try_from(unix_nanos / NANOS_PER_SEC)
            .map_err(|_| Error::TimestampRange { unix_nanos })?;
        let nanos = unix_nanos % NANOS_PER_SEC;
        // Nearest 2^-32 s; at most 4294967292 for 999999999 ns, so it fits.
        let fraction =
            ((u128::from(nanos) << 32) + u128::from(NANOS_PER_SEC / 2)) / u128::from(NANOS_PER_SEC);
        let fraction = u32::try_from(fraction).unwrap_or(u32::MAX);
        Ok(Self::from_parts(seconds, fraction))
    }

    /// Whole seconds since the Unix epoch.
    pub const fn seconds(self) -> u32 {
        (self.0 >> 32) as u32
    }

    /// Fraction of a second, in units of 2⁻³² s.
    pub const fn fraction(self) -> u32 {
        self.0 as u32
    }

    /// Nanoseconds since the Unix epoch, the fraction rounded to the nearest nanosecond.
    pub const fn unix_nanos(self) -> u64 {
        let nanos = ((self.fraction() as u64) * NANOS_PER_SEC + (1 << 31)) >> 32;
        self.seconds() as u64 * NANOS_PER_SEC + nanos
    }

    /// Seconds since the Unix epoch as a float (what pyigtl and Slicer show).
    pub fn as_secs_f64(self) -> f64 {
        f64::from(self.seconds()) + f64::from(self.fraction()) / 4_294_967_296.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn edges() {
        assert_eq!(Timestamp::from_unix_nanos(0).unwrap(), Timestamp::ZERO);
        let last = Timestamp::from_unix_nanos(999_999_999).unwrap();
        assert_eq!(last.fraction(), 4_294_967_292);
        assert_eq!(last.unix_nanos(), 999_999_999);
        // The largest fraction rounds up to the next whole second.
        assert_eq!(
            Timestamp::from_parts(7, u32::MAX).unix_nanos(),
            8 * NANOS_PER_SEC
        );
        let max = u64::from(u32::MAX) * NANOS_PER_SEC + 999_999_999;
        assert_eq!(Timestamp::from_unix_nanos(max).unwrap().unix_nanos(), max);
        assert!(matches!(
            Timestamp::from_unix_nanos(max + 1),
            Err(Error::TimestampRange { .. })
        ));
        assert_eq!(Timestamp::from_parts(3, 1 << 31).as_secs_f64(), 3.5);
    }

    proptest! {
        #[test]
        fn nanos_round_trip(n in 0u64..=(u64::from(u32::MAX) * NANOS_PER_SEC + 999_999_999)) {
            let t = Timestamp::from_unix_nanos(n).unwrap();
            prop_assert_eq!(t.unix_nanos(), n);
            prop_assert_eq!(u64::from(t.seconds()), n / NANOS_PER_SEC);
        }

        /// Every raw field maps to nanoseconds and back to within half a 2^-32 s unit.
        #[test]
        fn raw_close(raw in any::<u64>()) {
            let t = Timestamp(raw);
            let back = Timestamp::from_unix_nanos(t.unix_nanos());
            if let Ok(back) = back {
                let diff = (i128::from(back.0) - i128::from(raw)).abs();
                // 1 ns is 4.29 units; rounding twice is off by at most 2.15 + 0.5 units.
                prop_assert!(diff <= 3, "{raw:#x} -> {:#x}", back.0);
            }
        }
    }
}
