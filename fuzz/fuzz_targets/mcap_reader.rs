//! The MCAP reader (`emcal_log::LogReader`, and `FrameStream` on top, as `emcal fit`, `eval`,
//! `correct` read a log): no panic and bounded memory on any bytes; after an error or the end it
//! yields nothing more; it never claims to have read more bytes than the input holds; every
//! message on a frame topic either decodes or is an error, never a panic.
#![no_main]

use std::io::Cursor;

use emcal_log::{
    AURORA_CORRECTED, AURORA_FRAMES, Event, FrameStream, LogReader, LogRecord, REFERENCE_FRAMES,
    ReaderOptions, SERIAL, SerialMessage, TRUTH_AURORA,
};
use libfuzzer_sys::fuzz_target;

fn options(selector: u8) -> ReaderOptions {
    ReaderOptions::default()
        .with_read_size(1 + usize::from(selector & 0x3f) * 97)
        .with_record_length_limit(1 << 20)
        .with_validate_crcs(selector & 0x40 == 0)
}

fuzz_target!(|data: &[u8]| {
    let Some((&selector, bytes)) = data.split_first() else {
        return;
    };
    let mut reader = LogReader::new(Cursor::new(bytes), options(selector));
    let mut ended = false;
    while let Some(record) = reader.next_record() {
        match record {
            Ok(LogRecord::Message(m)) => {
                let _ = m.tracker_frame();
                if m.topic() == SERIAL {
                    let _ = SerialMessage::decode(m.topic(), m.log_time, &m.data);
                } else {
                    let _ = Event::decode(m.topic(), m.log_time, &m.data);
                }
            }
            Ok(_) => {}
            Err(_) => {
                ended = true;
                break;
            }
        }
    }
    let stats = reader.stats();
    assert!(stats.bytes_read <= bytes.len() as u64);
    assert!(stats.largest_read <= 1 + 0x3f * 97);
    if ended || reader.truncation().is_some() {
        assert!(reader.next_record().is_none(), "nothing after the end");
    }
    let reader = LogReader::new(Cursor::new(bytes), options(selector));
    let topics = [AURORA_FRAMES, AURORA_CORRECTED, REFERENCE_FRAMES, TRUTH_AURORA];
    for frame in FrameStream::new(reader, &topics) {
        if frame.is_err() {
            break;
        }
    }
});
