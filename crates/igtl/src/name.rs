//! Fixed-size name fields: `char[12]` type names, `char[20]` device and error names.
//!
//! On the wire a name is its bytes followed by NUL padding to the field's size (a name that fills
//! the field has no NUL). A [`Name`] holds the field inline (`Copy`, no allocation), so the encoder
//! can write it without touching the heap.

use crate::error::{Error, NameProblem, Result};

/// A name of at most `N` bytes of UTF-8 without NUL, stored as its wire field.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Name<const N: usize> {
    bytes: [u8; N],
    len: u8,
}

/// The message type field (`char[12]`, e.g. `TRANSFORM`).
pub type TypeName = Name<12>;
/// The device name field (`char[20]`, e.g. `Sensor0AToTracker`).
pub type DeviceName = Name<20>;

impl<const N: usize> Name<N> {
    /// The empty name (all NUL on the wire).
    pub const EMPTY: Self = Self {
        bytes: [0; N],
        len: 0,
    };

    /// A name from a field built at compile time (`len` bytes of ASCII, then NUL).
    pub(crate) const fn from_const(bytes: [u8; N], len: usize) -> Self {
        Self {
            bytes,
            len: len as u8,
        }
    }

    /// A name from text: at most `N` bytes, no NUL. `field` names the field in the error.
    pub fn new_for(field: &'static str, text: &str) -> Result<Self> {
        let raw = text.as_bytes();
        if raw.len() > N {
            return Err(Error::BadName {
                field,
                reason: NameProblem::TooLong {
                    len: raw.len(),
                    max: N,
                },
            });
        }
        if raw.contains(&0) {
            return Err(Error::BadName {
                field,
                reason: NameProblem::Nul,
            });
        }
        let mut bytes = [0; N];
        bytes[..raw.len()].copy_from_slice(raw);
        // N is 12 or 20 in this crate, so the length fits in a byte.
        let len = u8::try_from(raw.len()).map_err(|_| Error::BadName {
            field,
            reason: NameProblem::TooLong {
                len: raw.len(),
                max: usize::from(u8::MAX),
            },
        })?;
        Ok(Self { bytes, len })
    }

    /// A name from text (see [`Name::new_for`]).
    ///
    /// ```
    /// use emcal_igtl::DeviceName;
    /// assert_eq!(DeviceName::new("Sensor0AToTracker").unwrap().as_str(), "Sensor0AToTracker");
    /// assert!(DeviceName::new("a name longer than twenty bytes").is_err());
    /// ```
    pub fn new(text: &str) -> Result<Self> {
        Self::new_for("name", text)
    }

    /// Read a wire field: the bytes up to the first NUL (or all `N`), which must be UTF-8; what
    /// follows the first NUL is ignored (the standard pads with NUL).
    pub fn from_field(field: &'static str, wire: &[u8; N]) -> Result<Self> {
        let len = wire.iter().position(|&b| b == 0).unwrap_or(N);
        let text = std::str::from_utf8(&wire[..len]).map_err(|_| Error::BadName {
            field,
            reason: NameProblem::NotUtf8,
        })?;
        Self::new_for(field, text)
    }

    /// The wire field: the name, NUL-padded to `N` bytes.
    pub const fn field(&self) -> &[u8; N] {
        &self.bytes
    }

    /// The name as text.
    pub fn as_str(&self) -> &str {
        let len = usize::from(self.len).min(N);
        // Built only from a `&str` (whole), so the stored prefix is valid UTF-8.
        std::str::from_utf8(&self.bytes[..len]).unwrap_or("")
    }

    /// Whether the name is empty.
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl<const N: usize> Default for Name<N> {
    fn default() -> Self {
        Self::EMPTY
    }
}

impl<const N: usize> std::fmt::Debug for Name<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Debug::fmt(self.as_str(), f)
    }
}

impl<const N: usize> std::fmt::Display for Name<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl<const N: usize> PartialEq<str> for Name<N> {
    fn eq(&self, other: &str) -> bool {
        self.as_str() == other
    }
}

impl<const N: usize> PartialEq<&str> for Name<N> {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn full_field_has_no_nul() {
        let n = DeviceName::new("Sensor0ARawToTracker").unwrap();
        assert_eq!(n.field(), b"Sensor0ARawToTracker");
        assert_eq!(DeviceName::from_field("device", n.field()).unwrap(), n);
    }

    #[test]
    fn refusals() {
        assert!(matches!(
            TypeName::new("ABCDEFGHIJKLM"),
            Err(Error::BadName {
                reason: NameProblem::TooLong { len: 13, max: 12 },
                ..
            })
        ));
        assert!(matches!(
            TypeName::new("A\0B"),
            Err(Error::BadName {
                reason: NameProblem::Nul,
                ..
            })
        ));
        let mut wire = [0u8; 12];
        wire[0] = 0xFF;
        assert!(matches!(
            TypeName::from_field("type", &wire),
            Err(Error::BadName {
                reason: NameProblem::NotUtf8,
                ..
            })
        ));
        // Bytes after the first NUL are padding, whatever they are.
        let mut wire = *b"STATUS\0\0\0\0\0\0";
        wire[9] = b'x';
        assert_eq!(TypeName::from_field("type", &wire).unwrap(), "STATUS");
    }

    proptest! {
        #[test]
        fn round_trip(text in "[^\u{0}]{0,20}") {
            match DeviceName::new(&text) {
                Ok(n) => {
                    prop_assert_eq!(n.as_str(), text.as_str());
                    prop_assert_eq!(DeviceName::from_field("device", n.field()).unwrap(), n);
                }
                Err(_) => prop_assert!(text.len() > 20),
            }
        }

        #[test]
        fn any_field_no_panic(wire in any::<[u8; 20]>()) {
            if let Ok(n) = DeviceName::from_field("device", &wire) {
                prop_assert!(wire.starts_with(n.as_str().as_bytes()));
            }
        }
    }
}
