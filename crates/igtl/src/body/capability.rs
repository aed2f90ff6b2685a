//! `CAPABILITY`: the message types a peer can read, as `char[12]` type names (body size / 12 of
//! them). The query for it is `GET_CAPABIL` with an empty body.

use super::Content;
use crate::error::{Error, Result};
use crate::name::TypeName;

/// The type name.
pub const TYPE: &str = "CAPABILITY";
const ENTRY: usize = 12;

/// A CAPABILITY content: borrowed wire entries (decoded) or borrowed names (to encode).
#[derive(Debug, Clone, Copy)]
pub struct Capability<'a> {
    names: Names<'a>,
}

#[derive(Debug, Clone, Copy)]
enum Names<'a> {
    Wire(&'a [u8]),
    List(&'a [TypeName]),
}

impl<'a> Capability<'a> {
    /// The capability listing `types`.
    ///
    /// ```
    /// use emcal_igtl::{Capability, TypeName};
    /// let types = [TypeName::new("TRANSFORM").unwrap(), TypeName::new("STATUS").unwrap()];
    /// let cap = Capability::new(&types);
    /// assert_eq!(cap.types().collect::<Vec<_>>(), types);
    /// ```
    pub const fn new(types: &'a [TypeName]) -> Self {
        Self {
            names: Names::List(types),
        }
    }

    /// Decode a content whose size is a multiple of 12 and whose entries are names.
    pub fn decode(content: &'a [u8]) -> Result<Self> {
        if !content.len().is_multiple_of(ENTRY) {
            return Err(Error::BadContentSize {
                type_name: TYPE,
                size: content.len(),
                expected: "a multiple of 12",
            });
        }
        for entry in content.chunks_exact(ENTRY) {
            TypeName::from_field("capability", &crate::header::sub(entry, 0))?;
        }
        Ok(Self {
            names: Names::Wire(content),
        })
    }

    /// Number of types.
    pub fn len(&self) -> usize {
        match self.names {
            Names::Wire(b) => b.len() / ENTRY,
            Names::List(l) => l.len(),
        }
    }

    /// Whether it lists none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The types, in order.
    pub fn types(&self) -> impl Iterator<Item = TypeName> + 'a {
        let (wire, list): (&'a [u8], &'a [TypeName]) = match self.names {
            Names::Wire(b) => (b, &[]),
            Names::List(l) => (&[], l),
        };
        let from_wire = wire.chunks_exact(ENTRY).map(|entry| {
            // Checked in `decode`.
            TypeName::from_field("capability", &crate::header::sub(entry, 0))
                .unwrap_or(TypeName::EMPTY)
        });
        from_wire.chain(list.iter().copied())
    }
}

impl PartialEq for Capability<'_> {
    fn eq(&self, other: &Self) -> bool {
        self.types().eq(other.types())
    }
}

impl Content for Capability<'_> {
    fn type_name(&self) -> TypeName {
        super::type_name(TYPE.as_bytes())
    }

    fn content_len(&self) -> usize {
        self.len() * ENTRY
    }

    fn write_content(&self, out: &mut [u8]) {
        for (slot, name) in out.chunks_exact_mut(ENTRY).zip(self.types()) {
            slot.copy_from_slice(name.field());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn layout() {
        let types = [
            TypeName::new("TRANSFORM").unwrap(),
            TypeName::new("GET_CAPABIL").unwrap(),
        ];
        let cap = Capability::new(&types);
        let mut b = vec![0; cap.content_len()];
        cap.write_content(&mut b);
        assert_eq!(&b[..12], b"TRANSFORM\0\0\0");
        assert_eq!(&b[12..], b"GET_CAPABIL\0");
        assert_eq!(Capability::decode(&b).unwrap(), cap);
        assert!(Capability::decode(&b[..13]).is_err());
        assert!(Capability::decode(&[]).unwrap().is_empty());
    }

    proptest! {
        #[test]
        fn round_trip(names in proptest::collection::vec("[A-Z_]{1,12}", 0..8)) {
            let types: Vec<TypeName> = names.iter().map(|n| TypeName::new(n).unwrap()).collect();
            let cap = Capability::new(&types);
            let mut b = vec![0; cap.content_len()];
            cap.write_content(&mut b);
            let back = Capability::decode(&b).unwrap();
            prop_assert_eq!(back.types().collect::<Vec<_>>(), types);
        }

        #[test]
        fn any_bytes_no_panic(b in proptest::collection::vec(any::<u8>(), 0..60)) {
            if let Ok(cap) = Capability::decode(&b) {
                prop_assert_eq!(cap.types().count(), b.len() / 12);
            }
        }
    }
}
