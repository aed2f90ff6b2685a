//! Metadata of header version 2 messages: key/value pairs after the content.
//!
//! ```text
//!  | INDEX_COUNT u16 | KEY_SIZE u16, VALUE_ENCODING u16, VALUE_SIZE u32 (× count) | KEY VALUE (× count) |
//! ```
//!
//! Keys are UTF-8; each value carries its character set as an IANA MIBenum (3 = US-ASCII,
//! 106 = UTF-8).

use crate::error::{Error, NameProblem, Result};

/// IANA MIBenum of US-ASCII.
pub const ENCODING_US_ASCII: u16 = 3;
/// IANA MIBenum of UTF-8.
pub const ENCODING_UTF8: u16 = 106;

const INDEX_ENTRY: usize = 8;

/// One metadata entry, borrowed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MetaEntry<'a> {
    /// The key.
    pub key: &'a str,
    /// The value's character set (IANA MIBenum).
    pub encoding: u16,
    /// The value's bytes.
    pub value: &'a [u8],
}

impl<'a> MetaEntry<'a> {
    /// A text entry: US-ASCII if the value is ASCII, else UTF-8 (what pyigtl writes).
    pub fn text(key: &'a str, value: &'a str) -> Self {
        let encoding = if value.is_ascii() {
            ENCODING_US_ASCII
        } else {
            ENCODING_UTF8
        };
        Self {
            key,
            encoding,
            value: value.as_bytes(),
        }
    }

    /// The value as text, if its encoding is ASCII or UTF-8 and the bytes agree.
    pub fn value_str(&self) -> Option<&'a str> {
        match self.encoding {
            ENCODING_US_ASCII if self.value.is_ascii() => std::str::from_utf8(self.value).ok(),
            ENCODING_UTF8 => std::str::from_utf8(self.value).ok(),
            _ => None,
        }
    }
}

/// A checked metadata section of a received message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Metadata<'a> {
    index: &'a [u8],
    data: &'a [u8],
}

impl<'a> Metadata<'a> {
    /// Check a metadata section (`index_size` bytes of index, then the keys and values) and
    /// return it; an empty section (no index at all) is no metadata.
    pub fn parse(section: &'a [u8], index_size: u16) -> Result<Self> {
        let (index, data) = section
            .split_at_checked(usize::from(index_size))
            .ok_or(Error::BadExtendedHeader("metadata index past the body"))?;
        if index.is_empty() {
            if !data.is_empty() {
                return Err(Error::BadExtendedHeader("metadata without an index"));
            }
            return Ok(Self::default());
        }
        let count = match index {
            [a, b, ..] => usize::from(u16::from_be_bytes([*a, *b])),
            _ => return Err(Error::BadExtendedHeader("metadata index shorter than 2")),
        };
        if index.len() != 2 + INDEX_ENTRY * count {
            return Err(Error::BadExtendedHeader(
                "metadata index size is not 2 + 8 x its count",
            ));
        }
        let meta = Self { index, data };
        let mut total: u64 = 0;
        for i in 0..count {
            let (key_size, _, value_size) = meta.index_entry(i);
            total += key_size as u64 + value_size as u64;
        }
        if total != data.len() as u64 {
            return Err(Error::BadExtendedHeader(
                "metadata sizes disagree with the metadata size",
            ));
        }
        for entry in meta.iter_raw() {
            if std::str::from_utf8(entry.0).is_err() {
                return Err(Error::BadName {
                    field: "metadata key",
                    reason: NameProblem::NotUtf8,
                });
            }
        }
        Ok(meta)
    }

    /// A section that [`Metadata::parse`] accepted, from its two parts.
    pub(crate) fn from_checked(index: &'a [u8], data: &'a [u8]) -> Self {
        Self { index, data }
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.index.len().saturating_sub(2) / INDEX_ENTRY
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The entries in order.
    pub fn iter(&self) -> impl Iterator<Item = MetaEntry<'a>> + 'a {
        self.iter_raw().map(|(key, encoding, value)| MetaEntry {
            // Checked in `parse`.
            key: std::str::from_utf8(key).unwrap_or(""),
            encoding,
            value,
        })
    }

    /// The first entry with `key`.
    pub fn get(&self, key: &str) -> Option<MetaEntry<'a>> {
        self.iter().find(|e| e.key == key)
    }

    fn index_entry(&self, i: usize) -> (usize, u16, usize) {
        let e: [u8; INDEX_ENTRY] = crate::header::sub(self.index, 2 + INDEX_ENTRY * i);
        (
            usize::from(u16::from_be_bytes([e[0], e[1]])),
            u16::from_be_bytes([e[2], e[3]]),
            u32::from_be_bytes([e[4], e[5], e[6], e[7]]) as usize,
        )
    }

    fn iter_raw(&self) -> impl Iterator<Item = (&'a [u8], u16, &'a [u8])> + 'a {
        let meta = *self;
        let mut at = 0usize;
        (0..self.len()).map(move |i| {
            let (key_size, encoding, value_size) = meta.index_entry(i);
            let key = meta.data.get(at..at + key_size).unwrap_or(&[]);
            at += key_size;
            let value = meta.data.get(at..at + value_size).unwrap_or(&[]);
            at += value_size;
            (key, encoding, value)
        })
    }
}

/// The index size and the data size of `entries` as the extended header carries them.
pub(crate) fn sizes(entries: &[MetaEntry<'_>]) -> Result<(u16, u32)> {
    let index = entries
        .len()
        .checked_mul(INDEX_ENTRY)
        .and_then(|n| n.checked_add(2))
        .and_then(|n| u16::try_from(n).ok())
        .ok_or(Error::MetadataTooLarge(
            "more entries than the index size holds",
        ))?;
    let mut data: u32 = 0;
    for e in entries {
        if e.key.len() > usize::from(u16::MAX) {
            return Err(Error::MetadataTooLarge("key over 65535 bytes"));
        }
        data = u32::try_from(e.key.len() + e.value.len())
            .ok()
            .and_then(|n| data.checked_add(n))
            .ok_or(Error::MetadataTooLarge("over 4 GiB of keys and values"))?;
    }
    Ok((index, data))
}

/// Write the index and the data of `entries` into `out`, whose size is the sum of [`sizes`].
pub(crate) fn write(entries: &[MetaEntry<'_>], out: &mut [u8]) {
    let (index, data) = out.split_at_mut((2 + INDEX_ENTRY * entries.len()).min(out.len()));
    put(index, 0, &(entries.len() as u16).to_be_bytes());
    let mut at = 0;
    for (i, e) in entries.iter().enumerate() {
        let mut entry = [0u8; INDEX_ENTRY];
        entry[0..2].copy_from_slice(&(e.key.len() as u16).to_be_bytes());
        entry[2..4].copy_from_slice(&e.encoding.to_be_bytes());
        entry[4..8].copy_from_slice(&(e.value.len() as u32).to_be_bytes());
        put(index, 2 + INDEX_ENTRY * i, &entry);
        put(data, at, e.key.as_bytes());
        at += e.key.len();
        put(data, at, e.value);
        at += e.value.len();
    }
}

/// `out[at..at + bytes.len()] = bytes`, dropping what does not fit (never, for sized callers).
pub(crate) fn put(out: &mut [u8], at: usize, bytes: &[u8]) {
    if let Some(dst) = out.get_mut(at..at + bytes.len()) {
        dst.copy_from_slice(bytes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn encode(entries: &[MetaEntry<'_>]) -> (u16, Vec<u8>) {
        let (index, data) = sizes(entries).unwrap();
        let mut out = vec![0; usize::from(index) + data as usize];
        write(entries, &mut out);
        (index, out)
    }

    #[test]
    fn layout() {
        let entries = [MetaEntry::text("Unit", "mm"), MetaEntry::text("k", "é")];
        let (index, bytes) = encode(&entries);
        assert_eq!(index, 18);
        assert_eq!(&bytes[..2], &[0, 2]);
        assert_eq!(&bytes[2..10], &[0, 4, 0, 3, 0, 0, 0, 2]);
        assert_eq!(&bytes[10..18], &[0, 1, 0, 106, 0, 0, 0, 2]);
        assert_eq!(&bytes[18..], "Unitmmké".as_bytes());
        let meta = Metadata::parse(&bytes, index).unwrap();
        assert_eq!(meta.iter().collect::<Vec<_>>(), entries);
        assert_eq!(meta.get("k").unwrap().value_str(), Some("é"));
    }

    #[test]
    fn empty_forms() {
        assert!(Metadata::parse(&[], 0).unwrap().is_empty());
        assert!(Metadata::parse(&[0, 0], 2).unwrap().is_empty());
        assert!(Metadata::parse(&[0, 0, 1], 2).is_err());
        assert!(Metadata::parse(&[1], 0).is_err());
        assert!(Metadata::parse(&[0], 1).is_err());
        assert!(Metadata::parse(&[0, 1, 0, 0, 0, 0, 0, 0, 0, 0], 2).is_err());
    }

    proptest! {
        #[test]
        fn round_trip(pairs in proptest::collection::vec(("[a-zA-Z]{0,8}", ".{0,8}"), 0..6)) {
            let entries: Vec<_> = pairs.iter().map(|(k, v)| MetaEntry::text(k, v)).collect();
            let (index, bytes) = encode(&entries);
            let meta = Metadata::parse(&bytes, index).unwrap();
            prop_assert_eq!(meta.iter().collect::<Vec<_>>(), entries);
        }

        #[test]
        fn any_bytes_no_panic(bytes in proptest::collection::vec(any::<u8>(), 0..64), index in 0u16..70) {
            if let Ok(meta) = Metadata::parse(&bytes, index) {
                let n = meta.iter().count();
                prop_assert_eq!(n, meta.len());
            }
        }
    }
}
