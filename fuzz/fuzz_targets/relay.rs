//! The relay (emcal-proxy), driven by interleaved client and device bytes as the proxy's loop feeds
//! it: no panic, no error; without a calibration everything reaches the other side unchanged and in
//! order (commands up to their CR, replies up to the bytes the rewriter still holds); with the
//! shipped calibration the same input gives the same device bytes, client bytes of the same length
//! (but for at most one reply still held until its CRC),
//! the same raw log, and corrected records equal to offline correction of the raw ones.
#![no_main]

use std::io;
use std::sync::OnceLock;
use std::time::Instant;

use emcal_log::{Event, FrameRecord, SerialDirection};
use emcal_math::{Calibration, Corrector};
use emcal_ndi::Baud;
use emcal_ndi::rewrite::MAX_HELD;
use emcal_proxy::relay::{DEFAULT_BAUD, MAX_COMMAND};
use emcal_proxy::{CorrectStats, Relay, RelayIo, RelayOptions, Selection, correct_record};
use libfuzzer_sys::fuzz_target;

#[derive(Default)]
struct Capture {
    device: Vec<u8>,
    client: Vec<u8>,
    frames: Vec<(FrameRecord, Option<FrameRecord>)>,
}

impl RelayIo for Capture {
    fn to_device(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.device.extend_from_slice(bytes);
        Ok(())
    }
    fn to_client(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.client.extend_from_slice(bytes);
        Ok(())
    }
    fn set_device_baud(&mut self, _bps: u32) -> io::Result<()> {
        Ok(())
    }
    fn device_break(&mut self) -> io::Result<()> {
        Ok(())
    }
    fn frame(&mut self, raw: &FrameRecord, corrected: Option<&FrameRecord>) {
        self.frames.push((*raw, corrected.copied()));
    }
    fn serial(&mut self, _: SerialDirection, _: u64, _: &[u8]) {}
    fn event(&mut self, _: u64, _: Event) {}
    fn device_version(&mut self, _: &str) {}
    fn wall_ns(&self) -> u64 {
        0
    }
}

fn corrector() -> &'static Corrector {
    static C: OnceLock<Corrector> = OnceLock::new();
    C.get_or_init(|| {
        let text = include_str!("../../calib/example-default-seed1.json");
        Calibration::from_json(text)
            .expect("the shipped calibration loads")
            .corrector()
    })
}

/// Input: a run of (control byte, bytes): bit 7 of the control byte says device (1) or client
/// (0), the low 7 bits + 1 the length.
fn run(data: &[u8], corrector: Option<Corrector>) -> (Capture, Vec<u8>, Vec<u8>) {
    let options = RelayOptions::default()
        .with_device_bauds(Baud::ALL.iter().map(|b| b.bits_per_second()).collect())
        .with_check_client_baud(false);
    let mut relay = Relay::new(options, corrector, DEFAULT_BAUD);
    let mut io = Capture::default();
    let (mut from_client, mut from_device) = (Vec::new(), Vec::new());
    let mut rest = data;
    while let Some((&ctl, tail)) = rest.split_first() {
        let n = (usize::from(ctl & 0x7F) + 1).min(tail.len());
        let (piece, tail) = tail.split_at(n);
        rest = tail;
        if ctl & 0x80 != 0 {
            from_device.extend_from_slice(piece);
            relay
                .on_device_bytes(piece, Instant::now(), &mut io)
                .expect("device bytes");
        } else {
            from_client.extend_from_slice(piece);
            relay
                .on_client_bytes(piece, None, &mut io)
                .expect("client bytes");
        }
    }
    (io, from_client, from_device)
}

fuzz_target!(|data: &[u8]| {
    let (plain, from_client, from_device) = run(data, None);
    // Commands: forwarded whole, in order; only an unfinished one (no CR, short) is still held.
    assert!(from_client.starts_with(&plain.device));
    let unsent = &from_client[plain.device.len()..];
    assert!(!unsent.contains(&b'\r') && unsent.len() < MAX_COMMAND);
    // Replies: byte for byte, in order, but for what the rewriter still holds.
    assert!(from_device.starts_with(&plain.client));
    assert!(from_device.len() - plain.client.len() <= MAX_HELD);
    assert!(plain.frames.iter().all(|(_, c)| c.is_none()));

    let (fixed, _, _) = run(data, Some(corrector().clone()));
    assert_eq!(fixed.device, plain.device);
    // With a calibration a BX/TX reply is held whole until its CRC is known (issue 11, F5), so at
    // the end of the input up to one reply may still be held; what went out has the same length.
    assert!(fixed.client.len() <= plain.client.len());
    assert!(plain.client.len() - fixed.client.len() <= MAX_HELD);
    assert_eq!(fixed.frames.len(), plain.frames.len());
    let mut stats = CorrectStats::default();
    let selection = Selection::default();
    for ((raw, corrected), (plain_raw, _)) in fixed.frames.iter().zip(&plain.frames) {
        // Debug text: NaN poses compare equal to themselves.
        assert_eq!(format!("{raw:?}"), format!("{plain_raw:?}"));
        let offline = correct_record(raw, corrector(), &selection, &mut stats);
        assert_eq!(format!("{corrected:?}"), format!("{:?}", Some(offline)));
    }
});
