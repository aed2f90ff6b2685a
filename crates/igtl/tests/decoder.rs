//! The decoder against the encoder: round trips of whole streams in any chunking, and malformed or
//! hostile input (bad CRC, bad or huge body size, bad extended header, random bytes), which must
//! give a typed error and never a panic.

use emcal_igtl::{
    Body, Capability, Decoder, DecoderOptions, DeviceName, Empty, Envelope, Error, HEADER_SIZE,
    Header, HeaderVersion, MetaEntry, Name, Raw, Status, StatusCode, Timestamp, Transform,
    TypeName, crc64, encode_to_vec,
};
use proptest::prelude::*;

/// An owned description of one message.
#[derive(Debug, Clone)]
struct Spec {
    v2: bool,
    device: String,
    timestamp: u64,
    message_id: u32,
    metadata: Vec<(String, String)>,
    content: ContentSpec,
}

#[derive(Debug, Clone)]
enum ContentSpec {
    Transform([f32; 12]),
    Status {
        code: u16,
        subcode: i64,
        name: String,
        message: String,
    },
    Capability(Vec<String>),
    GetCapability,
    Raw {
        type_name: String,
        bytes: Vec<u8>,
    },
}

fn content_spec() -> impl Strategy<Value = ContentSpec> {
    prop_oneof![
        proptest::array::uniform12(-1e4f32..1e4).prop_map(ContentSpec::Transform),
        (any::<u16>(), any::<i64>(), "[ -~]{0,20}", "[^\u{0}]{0,30}").prop_map(
            |(code, subcode, name, message)| ContentSpec::Status {
                code,
                subcode,
                name,
                message
            }
        ),
        proptest::collection::vec("[A-Z_]{1,12}", 0..5).prop_map(ContentSpec::Capability),
        Just(ContentSpec::GetCapability),
        (
            "(STRING|POINT|X)",
            proptest::collection::vec(any::<u8>(), 0..40)
        )
            .prop_map(|(type_name, bytes)| ContentSpec::Raw { type_name, bytes }),
    ]
}

fn spec() -> impl Strategy<Value = Spec> {
    (
        any::<bool>(),
        "[A-Za-z0-9]{0,20}",
        any::<u64>(),
        any::<u32>(),
        proptest::collection::vec(("[a-z]{1,6}", ".{0,6}"), 0..3),
        content_spec(),
    )
        .prop_map(
            |(v2, device, timestamp, message_id, metadata, content)| Spec {
                v2,
                device,
                timestamp,
                message_id: if v2 { message_id } else { 0 },
                metadata: if v2 { metadata } else { Vec::new() },
                content,
            },
        )
}

fn encode_spec(s: &Spec) -> Vec<u8> {
    let device = DeviceName::new(&s.device).unwrap();
    let base = if s.v2 {
        Envelope::v2(device, Timestamp(s.timestamp)).with_message_id(s.message_id)
    } else {
        Envelope::v1(device, Timestamp(s.timestamp))
    };
    let meta: Vec<MetaEntry<'_>> = s
        .metadata
        .iter()
        .map(|(k, v)| MetaEntry::text(k, v))
        .collect();
    let env = base.with_metadata(&meta);
    match &s.content {
        ContentSpec::Transform(v) => encode_to_vec(&env, &Transform::from_wire_values(*v)),
        ContentSpec::Status {
            code,
            subcode,
            name,
            message,
        } => encode_to_vec(
            &env,
            &Status {
                code: StatusCode(*code),
                subcode: *subcode,
                error_name: Name::new(name).unwrap(),
                message,
            },
        ),
        ContentSpec::Capability(names) => {
            let types: Vec<TypeName> = names.iter().map(|n| TypeName::new(n).unwrap()).collect();
            encode_to_vec(&env, &Capability::new(&types))
        }
        ContentSpec::GetCapability => encode_to_vec(&env, &Empty::get_capability()),
        ContentSpec::Raw { type_name, bytes } => encode_to_vec(
            &env,
            &Raw {
                type_name: TypeName::new(type_name).unwrap(),
                content: bytes,
            },
        ),
    }
    .unwrap()
}

/// Checks one decoded message against its description.
fn check(m: &emcal_igtl::Message<'_>, s: &Spec) -> Result<(), TestCaseError> {
    let want_version = if s.v2 {
        HeaderVersion::V2
    } else {
        HeaderVersion::V1
    };
    prop_assert_eq!(m.header.version, want_version);
    prop_assert_eq!(m.header.device_name.as_str(), s.device.as_str());
    prop_assert_eq!(m.header.timestamp, Timestamp(s.timestamp));
    prop_assert_eq!(m.message_id(), s.message_id);
    let meta: Vec<(String, String)> = m
        .metadata
        .iter()
        .map(|e| (e.key.to_owned(), e.value_str().unwrap_or("?").to_owned()))
        .collect();
    prop_assert_eq!(&meta, &s.metadata);
    let body = m.body().map_err(|e| TestCaseError::fail(e.to_string()))?;
    match (&s.content, body) {
        (ContentSpec::Transform(v), Body::Transform(t)) => prop_assert_eq!(t.wire_values(), *v),
        (
            ContentSpec::Status {
                code,
                subcode,
                name,
                message,
            },
            Body::Status(st),
        ) => {
            prop_assert_eq!(st.code, StatusCode(*code));
            prop_assert_eq!(st.subcode, *subcode);
            prop_assert_eq!(st.error_name.as_str(), name.as_str());
            prop_assert_eq!(st.message, message.as_str());
        }
        (ContentSpec::Capability(names), Body::Capability(c)) => {
            let got: Vec<String> = c.types().map(|t| t.as_str().to_owned()).collect();
            prop_assert_eq!(&got, names);
        }
        (ContentSpec::GetCapability, Body::GetCapability) => {}
        (ContentSpec::Raw { type_name, bytes }, Body::Other(raw)) => {
            prop_assert_eq!(raw.type_name.as_str(), type_name.as_str());
            prop_assert_eq!(raw.content, &bytes[..]);
        }
        (want, got) => prop_assert!(false, "wanted {want:?}, got {got:?}"),
    }
    Ok(())
}

/// Feeds `stream` in chunks of the given sizes (cycled) and checks every message in order.
fn decode_in_chunks(stream: &[u8], specs: &[Spec], chunks: &[usize]) -> Result<(), TestCaseError> {
    let mut decoder = Decoder::new();
    let mut seen = 0;
    let mut at = 0;
    let mut sizes = chunks.iter().cycle();
    while at < stream.len() {
        let n = (*sizes.next().unwrap_or(&1)).clamp(1, stream.len() - at);
        decoder.push(&stream[at..at + n]);
        at += n;
        while let Some(m) = decoder
            .next_message()
            .map_err(|e| TestCaseError::fail(e.to_string()))?
        {
            prop_assert!(seen < specs.len());
            check(&m, &specs[seen])?;
            seen += 1;
        }
        if at < stream.len() {
            prop_assert!(decoder.needed() >= 1);
        }
    }
    prop_assert_eq!(seen, specs.len());
    prop_assert_eq!(decoder.buffered(), 0);
    prop_assert!(decoder.finish().is_ok());
    Ok(())
}

proptest! {
    #[test]
    fn stream_round_trip_any_chunks(
        specs in proptest::collection::vec(spec(), 1..6),
        chunks in proptest::collection::vec(1usize..200, 1..8),
    ) {
        let stream: Vec<u8> = specs.iter().flat_map(encode_spec).collect();
        decode_in_chunks(&stream, &specs, &chunks)?;
    }

    #[test]
    fn stream_round_trip_one_byte_at_a_time(specs in proptest::collection::vec(spec(), 1..4)) {
        let stream: Vec<u8> = specs.iter().flat_map(encode_spec).collect();
        decode_in_chunks(&stream, &specs, &[1])?;
    }

    /// Any single flipped byte: an error or messages, never a panic; a flipped body byte is
    /// always caught by the CRC.
    #[test]
    fn corrupted_byte_never_panics(s in spec(), pos in any::<prop::sample::Index>(), flip in 1u8..=255) {
        let mut stream = encode_spec(&s);
        let i = pos.index(stream.len());
        stream[i] ^= flip;
        let mut decoder = Decoder::new();
        decoder.push(&stream);
        let result = drain(&mut decoder);
        if i >= HEADER_SIZE {
            prop_assert!(matches!(result, Err(Error::BadCrc { .. })), "{result:?}");
        }
    }

    #[test]
    fn random_bytes_never_panic(
        bytes in proptest::collection::vec(any::<u8>(), 0..400),
        chunk in 1usize..64,
    ) {
        let mut decoder = Decoder::with_options(DecoderOptions::default().with_max_body(256));
        for piece in bytes.chunks(chunk) {
            decoder.push(piece);
            if drain(&mut decoder).is_err() {
                break;
            }
        }
        let _ = decoder.finish();
    }

    /// Random bytes behind a valid header with a right CRC: framing holds, contents may not.
    #[test]
    fn random_bodies_never_panic(
        v2 in any::<bool>(),
        type_name in "(TRANSFORM|STATUS|CAPABILITY|GET_CAPABIL|OTHER)",
        body in proptest::collection::vec(any::<u8>(), 0..120),
    ) {
        let stream = with_header(if v2 { 2 } else { 1 }, &type_name, &body, None);
        let mut decoder = Decoder::new();
        decoder.push(&stream);
        if let Ok(Some(m)) = decoder.next_message() {
            let _ = m.body();
            let _ = m.metadata.iter().count();
        }
    }
}

/// Pulls every message; the count, or the first error.
fn drain(decoder: &mut Decoder) -> Result<usize, Error> {
    let mut n = 0;
    while let Some(m) = decoder.next_message()? {
        let _ = m.body();
        n += 1;
    }
    Ok(n)
}

/// A message with a hand-made header: `body_size` as given (default the body's length), the
/// right CRC.
fn with_header(version: u16, type_name: &str, body: &[u8], body_size: Option<u64>) -> Vec<u8> {
    let h = Header {
        version: if version == 2 {
            HeaderVersion::V2
        } else {
            HeaderVersion::V1
        },
        type_name: TypeName::new(type_name).unwrap(),
        device_name: DeviceName::new("Hostile").unwrap(),
        timestamp: Timestamp::ZERO,
        body_size: body_size.unwrap_or(body.len() as u64),
        crc: crc64(body),
    };
    let mut out = h.to_bytes().to_vec();
    out[..2].copy_from_slice(&version.to_be_bytes());
    out.extend_from_slice(body);
    out
}

#[test]
fn bad_crc_stops_the_decoder() {
    let good = encode_to_vec(
        &Envelope::v1(DeviceName::new("T").unwrap(), Timestamp::ZERO),
        &Transform::IDENTITY,
    )
    .unwrap();
    let mut bad = good.clone();
    bad[HEADER_SIZE + 5] ^= 0x40;
    let mut decoder = Decoder::new();
    decoder.push(&good);
    decoder.push(&bad);
    decoder.push(&good);
    assert!(decoder.next_message().unwrap().is_some());
    let err = decoder.next_message().unwrap_err();
    assert!(matches!(err, Error::BadCrc { .. }), "{err:?}");
    // Stopped: the same error again, more bytes ignored, and finish reports it.
    decoder.push(&good);
    assert_eq!(decoder.next_message().unwrap_err(), err);
    assert_eq!(decoder.finish(), Err(err));
    assert_eq!(decoder.needed(), 0);
    decoder.reset();
    decoder.push(&good);
    assert!(decoder.next_message().unwrap().is_some());
}

#[test]
fn huge_body_size_is_refused_from_the_header_alone() {
    for size in [u64::MAX, (16 << 20) + 1] {
        let stream = with_header(1, "IMAGE", &[], Some(size));
        let mut decoder = Decoder::new();
        decoder.push(&stream[..HEADER_SIZE - 1]);
        assert!(decoder.next_message().unwrap().is_none());
        decoder.push(&stream[HEADER_SIZE - 1..]);
        assert_eq!(
            decoder.next_message().unwrap_err(),
            Error::BodyTooLarge {
                size,
                max: 16 << 20
            }
        );
    }
    // Exactly at the limit is fine (it waits for the body).
    let stream = with_header(1, "IMAGE", &[], Some(16 << 20));
    let mut decoder = Decoder::new();
    decoder.push(&stream);
    assert!(decoder.next_message().unwrap().is_none());
    assert_eq!(decoder.needed(), 16 << 20);
    // No limit at all: a size past the address space is still refused, without a panic.
    let mut decoder = Decoder::with_options(DecoderOptions::default().with_max_body(u64::MAX));
    decoder.push(&with_header(1, "IMAGE", &[], Some(u64::MAX)));
    assert!(matches!(
        decoder.next_message(),
        Err(Error::BodyTooLarge { .. })
    ));
    // A custom limit.
    let mut decoder = Decoder::with_options(DecoderOptions::default().with_max_body(47));
    decoder.push(
        &encode_to_vec(
            &Envelope::v1(DeviceName::EMPTY, Timestamp::ZERO),
            &Transform::IDENTITY,
        )
        .unwrap(),
    );
    assert_eq!(
        decoder.next_message().unwrap_err(),
        Error::BodyTooLarge { size: 48, max: 47 }
    );
}

#[test]
fn wrong_body_size_for_the_type() {
    // A TRANSFORM whose header says 40 bytes (CRC over those 40): framed, but its content is refused.
    let content = Transform::IDENTITY.to_bytes();
    let stream = with_header(1, "TRANSFORM", &content[..40], None);
    let mut decoder = Decoder::new();
    decoder.push(&stream);
    let m = decoder.next_message().unwrap().unwrap();
    assert!(matches!(
        m.body(),
        Err(Error::BadContentSize { size: 40, .. })
    ));
    // A body size larger than what follows: truncated at the end of the stream.
    let stream = with_header(1, "TRANSFORM", &content, Some(60));
    let mut decoder = Decoder::new();
    decoder.push(&stream);
    assert!(decoder.next_message().unwrap().is_none());
    assert_eq!(
        decoder.finish(),
        Err(Error::Truncated {
            need: 118,
            have: 106
        })
    );
    // A header cut short.
    let mut decoder = Decoder::new();
    decoder.push(&stream[..10]);
    assert_eq!(
        decoder.finish(),
        Err(Error::Truncated { need: 58, have: 10 })
    );
}

#[test]
fn bad_version_and_names() {
    let mut decoder = Decoder::new();
    decoder.push(&with_header(3, "TRANSFORM", &[], None));
    assert_eq!(
        decoder.next_message().unwrap_err(),
        Error::UnsupportedVersion(3)
    );
    let mut stream = with_header(1, "TRANSFORM", &[], None);
    stream[14] = 0xFF;
    let mut decoder = Decoder::new();
    decoder.push(&stream);
    assert!(matches!(
        decoder.next_message().unwrap_err(),
        Error::BadName {
            field: "device",
            ..
        }
    ));
}

#[test]
fn bad_extended_headers() {
    let ext = |size: u16, meta_header: u16, meta: u32| {
        let mut b = Vec::new();
        b.extend_from_slice(&size.to_be_bytes());
        b.extend_from_slice(&meta_header.to_be_bytes());
        b.extend_from_slice(&meta.to_be_bytes());
        b.extend_from_slice(&7u32.to_be_bytes());
        b
    };
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (vec![0; 11], "body shorter than 12"),
        (ext(11, 0, 0), "extended header size below 12"),
        (ext(13, 0, 0), "extended header past the body"),
        (ext(12, 2, 0), "metadata past the body"),
        (
            [ext(12, 2, 1), vec![0, 0, b'x']].concat(),
            "data without index entries",
        ),
        (
            [
                ext(12, 10, 3),
                vec![0, 1, 0, 1, 0, 3, 0, 0, 0, 1, b'k', b'v', b'w'],
            ]
            .concat(),
            "sizes disagree",
        ),
    ];
    for (body, what) in cases {
        let mut decoder = Decoder::new();
        decoder.push(&with_header(2, "STATUS", &body, None));
        let err = decoder.next_message().unwrap_err();
        assert!(
            matches!(err, Error::BadExtendedHeader(_)),
            "{what}: {err:?}"
        );
    }
    // A larger extended header is skipped; no metadata section at all is accepted.
    let mut body = ext(16, 0, 0);
    body.extend_from_slice(&[9, 9, 9, 9]);
    body.extend_from_slice(&Transform::IDENTITY.to_bytes());
    let mut decoder = Decoder::new();
    decoder.push(&with_header(2, "TRANSFORM", &body, None));
    let m = decoder.next_message().unwrap().unwrap();
    assert_eq!(m.message_id(), 7);
    assert!(m.metadata.is_empty());
    assert_eq!(m.body().unwrap(), Body::Transform(Transform::IDENTITY));
}
