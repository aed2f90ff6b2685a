//! Message contents: one small file per type, each with `decode` from the content bytes and a
//! [`Content`] implementation for the encoder.

pub mod capability;
pub mod status;
pub mod transform;

use crate::error::Result;
use crate::name::TypeName;

pub use capability::Capability;
pub use status::{Status, StatusCode};
pub use transform::Transform;

/// Something the encoder can put in a message: a type name and content bytes of a known size.
pub trait Content {
    /// The header's type name, e.g. `TRANSFORM`.
    fn type_name(&self) -> TypeName;

    /// Size of the content in bytes.
    fn content_len(&self) -> usize;

    /// Write the content into `out`, which is exactly [`Content::content_len`] bytes long.
    fn write_content(&self, out: &mut [u8]);

    /// Refuse content that cannot be written faithfully (checked before anything is written).
    fn check(&self) -> Result<()> {
        Ok(())
    }
}

/// A message with no content: queries such as `GET_CAPABIL`, `GET_STATUS`, `GET_TRANS`,
/// `STT_TDATA`, `STP_TDATA`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Empty(pub TypeName);

impl Empty {
    /// `GET_CAPABIL`: asks for a [`Capability`] reply.
    pub const fn get_capability() -> Self {
        Self(type_name(b"GET_CAPABIL"))
    }

    /// `GET_STATUS`: asks for a [`Status`] reply.
    pub const fn get_status() -> Self {
        Self(type_name(b"GET_STATUS"))
    }
}

impl Content for Empty {
    fn type_name(&self) -> TypeName {
        self.0
    }

    fn content_len(&self) -> usize {
        0
    }

    fn write_content(&self, _out: &mut [u8]) {}
}

/// Content given as bytes, for any other type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Raw<'a> {
    /// The type name.
    pub type_name: TypeName,
    /// The content bytes.
    pub content: &'a [u8],
}

impl Content for Raw<'_> {
    fn type_name(&self) -> TypeName {
        self.type_name
    }

    fn content_len(&self) -> usize {
        self.content.len()
    }

    fn write_content(&self, out: &mut [u8]) {
        out.copy_from_slice(self.content);
    }
}

/// A decoded content, by the header's type name.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Body<'a> {
    /// `TRANSFORM`.
    Transform(Transform),
    /// `STATUS`.
    Status(Status<'a>),
    /// `CAPABILITY`.
    Capability(Capability<'a>),
    /// `GET_CAPABIL` (its content, if any, is ignored).
    GetCapability,
    /// `GET_STATUS` (its content, if any, is ignored).
    GetStatus,
    /// Any other type, undecoded.
    Other(Raw<'a>),
}

impl<'a> Body<'a> {
    /// Decode `content` as the type `type_name` says.
    pub fn decode(type_name: TypeName, content: &'a [u8]) -> Result<Self> {
        Ok(match type_name.as_str() {
            transform::TYPE => Self::Transform(Transform::decode(content)?),
            status::TYPE => Self::Status(Status::decode(content)?),
            capability::TYPE => Self::Capability(Capability::decode(content)?),
            "GET_CAPABIL" => Self::GetCapability,
            "GET_STATUS" => Self::GetStatus,
            _ => Self::Other(Raw { type_name, content }),
        })
    }
}

/// A type name from a constant of at most 12 bytes without NUL (checked by the callers' tests).
pub(crate) const fn type_name(name: &[u8]) -> TypeName {
    let mut field = [0u8; 12];
    let mut i = 0;
    while i < name.len() && i < 12 {
        field[i] = name[i];
        i += 1;
    }
    TypeName::from_const(field, i)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_names() {
        assert_eq!(Empty::get_capability().0, "GET_CAPABIL");
        assert_eq!(Empty::get_status().0, "GET_STATUS");
        assert_eq!(
            Body::decode(Empty::get_capability().0, &[]).unwrap(),
            Body::GetCapability
        );
        let other = TypeName::new("STRING").unwrap();
        assert_eq!(
            Body::decode(other, b"xy").unwrap(),
            Body::Other(Raw {
                type_name: other,
                content: b"xy"
            })
        );
    }
}
