//! Unit tests of the relay with mock ports: canned device replies fed in 1-byte chunks, COMM
//! mirroring and refusal, the local reset path, the client-baud check.

use super::*;
use crate::policy::correct_record;
use emcal_log::{Reason, ToolSample, ToolStatus};
use emcal_math::{ErrorSample, FitOptions, ModelSpec, SafetyBound, fit_model};
use emcal_ndi::codec::Reply;
use emcal_ndi::codec::bx::{BxHandle, BxReply, HandleData};
use emcal_ndi::codec::tx::{TxData, TxHandle, TxReply};
use emcal_ndi::{RESET_REPLY, crc16};
use nalgebra::{Point3, Vector3};

/// Records everything the relay does.
#[derive(Default)]
struct Mock {
    device: Vec<u8>,
    client: Vec<u8>,
    bauds: Vec<u32>,
    breaks: usize,
    frames: Vec<(FrameRecord, Option<FrameRecord>)>,
    events: Vec<Event>,
    versions: Vec<String>,
    serial: Vec<(SerialDirection, Vec<u8>)>,
}

impl Mock {
    /// The device bytes in the serial log, in order.
    fn device_bytes_logged(&self) -> Vec<u8> {
        self.serial
            .iter()
            .filter(|(d, _)| *d == SerialDirection::FromDevice)
            .flat_map(|(_, b)| b.iter().copied())
            .collect()
    }
}

impl RelayIo for Mock {
    fn to_device(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.device.extend_from_slice(bytes);
        Ok(())
    }
    fn to_client(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.client.extend_from_slice(bytes);
        Ok(())
    }
    fn set_device_baud(&mut self, bps: u32) -> io::Result<()> {
        self.bauds.push(bps);
        Ok(())
    }
    fn device_break(&mut self) -> io::Result<()> {
        self.breaks += 1;
        Ok(())
    }
    fn frame(&mut self, raw: &FrameRecord, corrected: Option<&FrameRecord>) {
        self.frames.push((*raw, corrected.copied()));
    }
    fn serial(&mut self, direction: SerialDirection, _log_time: u64, bytes: &[u8]) {
        self.serial.push((direction, bytes.to_vec()));
    }
    fn event(&mut self, _log_time: u64, event: Event) {
        self.events.push(event);
    }
    fn device_version(&mut self, text: &str) {
        self.versions.push(text.to_owned());
    }
    fn wall_ns(&self) -> u64 {
        1_000
    }
}

fn bx_reply() -> Vec<u8> {
    BxReply {
        handles: vec![
            BxHandle {
                handle: 0x0A,
                data: HandleData::Valid {
                    q: [0.5, 0.5, -0.5, 0.5],
                    t: [10.0, -20.0, -200.0],
                    rms: 0.1,
                    port_status: 0x31,
                    frame: 77,
                },
            },
            BxHandle {
                handle: 0x0B,
                data: HandleData::Missing {
                    port_status: 0x31,
                    frame: 77,
                },
            },
        ],
        system_status: 0,
    }
    .to_bytes()
    .expect("encode BX")
}

fn tx_reply() -> Vec<u8> {
    TxReply {
        handles: vec![TxHandle {
            handle: 0x0A,
            data: TxData::Valid {
                q: [0.5, 0.5, -0.5, 0.5],
                t: [10.0, -20.0, -200.0],
                err: 0.1,
                port_status: 0x31,
                frame: 78,
            },
        }],
        system_status: 0,
    }
    .to_bytes()
    .expect("encode TX")
}

/// A corrector whose field is a constant offset of (0.5, -0.25, 1.0) mm and a small rotation
/// over the box [-300, 300]² × [-500, 0].
fn corrector() -> Corrector {
    let mut samples = Vec::new();
    for i in 0..6 {
        for j in 0..6 {
            for k in 0..6 {
                samples.push(ErrorSample {
                    p: Point3::new(
                        -300.0 + 120.0 * f64::from(i),
                        -300.0 + 120.0 * f64::from(j),
                        -500.0 + 100.0 * f64::from(k),
                    ),
                    e: Vector3::new(0.5, -0.25, 1.0),
                    r: Vector3::new(0.001, 0.0, -0.002),
                    a: Vector3::z(),
                    w: 1.0,
                    axis_only: false,
                });
            }
        }
    }
    let model = fit_model(
        &ModelSpec::Bernstein { degree: 1 },
        &samples,
        &FitOptions::default(),
    )
    .expect("fit");
    let bound = SafetyBound::from_samples(&samples);
    Corrector::new(
        model,
        SafetyBound {
            position_mm: bound.position_mm * 2.0,
            orientation_deg: bound.orientation_deg * 2.0,
        },
    )
}

fn relay(corrector: Option<Corrector>) -> Relay {
    Relay::new(RelayOptions::default(), corrector, DEFAULT_BAUD)
}

fn feed_bytewise(r: &mut Relay, bytes: &[u8], io: &mut Mock) {
    for b in bytes {
        r.on_device_bytes(std::slice::from_ref(b), Instant::now(), io)
            .expect("device bytes");
    }
}

#[test]
fn transparent_bx_in_one_byte_chunks_is_forwarded_unchanged_and_logged() {
    let mut r = relay(None);
    let mut io = Mock::default();
    r.on_client_bytes(b"BX:080100EC\r", Some(9600), &mut io)
        .unwrap();
    assert_eq!(io.device, b"BX:080100EC\r");
    let reply = bx_reply();
    feed_bytewise(&mut r, &reply, &mut io);
    assert_eq!(io.client, reply);
    assert_eq!(io.frames.len(), 1);
    let (raw, corrected) = &io.frames[0];
    assert!(corrected.is_none());
    assert_eq!(raw.len(), 2);
    let t = raw.tools()[0];
    assert_eq!(
        (t.handle, t.status, t.frame),
        (0x0A, ToolStatus::Ok, Some(77))
    );
    assert_eq!(t.t, [10.0, -20.0, -200.0]);
    assert_eq!(raw.tools()[1].status, ToolStatus::Missing);
    assert_eq!(r.stats().frames, 1);
    assert_eq!(r.latency().count(), 1);
}

#[test]
fn corrected_bx_matches_correct_record_and_keeps_a_right_crc() {
    let c = corrector();
    let mut r = relay(Some(c.clone()));
    let mut io = Mock::default();
    r.on_client_bytes(b"BX 0801\r", None, &mut io).unwrap();
    let reply = bx_reply();
    feed_bytewise(&mut r, &reply, &mut io);
    assert_eq!(io.client.len(), reply.len());
    assert_ne!(io.client, reply, "the pose must have been rewritten");
    let sent = BxReply::decode(&io.client).expect("client got a valid BX (right CRC)");
    let (raw, corrected) = io.frames[0];
    let corrected = corrected.expect("corrected frame");
    let ct = corrected.tools()[0];
    assert_eq!(ct.corrected, Some(true));
    assert_eq!(corrected.tools()[1].reason, Some(Reason::NotOk));
    // The raw position moved by about the field's offset.
    let dt: Vec<f64> = (0..3).map(|i| raw.tools()[0].t[i] - ct.t[i]).collect();
    for (d, want) in dt.iter().zip([0.5, -0.25, 1.0]) {
        assert!((d - want).abs() < 1e-6, "offset {dt:?}");
    }
    // The wire carries the logged correction to float32 precision.
    let HandleData::Valid { q, t, .. } = sent.handles[0].data else {
        panic!("valid tool expected");
    };
    for (a, b) in t.iter().zip(ct.t) {
        assert!((f64::from(*a) - b).abs() < 1e-4);
    }
    for (a, b) in q.iter().zip(ct.q) {
        assert!((f64::from(*a) - b).abs() < 1e-6);
    }
    assert_eq!(r.stats().correction.corrected, 1);
}

#[test]
fn corrected_tx_in_one_byte_chunks() {
    let mut r = relay(Some(corrector()));
    let mut io = Mock::default();
    r.on_client_bytes(b"TX:0801C19B\r", None, &mut io).unwrap();
    let reply = tx_reply();
    feed_bytewise(&mut r, &reply, &mut io);
    let sent = TxReply::decode(&io.client).expect("client got a valid TX");
    let TxData::Valid { t, .. } = sent.handles[0].data else {
        panic!("valid tool expected");
    };
    let ct = io.frames[0].1.expect("corrected").tools()[0];
    for (a, b) in t.iter().zip(ct.t) {
        assert!((a - b).abs() <= 0.005 + 1e-9, "{t:?} vs {:?}", ct.t);
    }
    assert!((t[0] - 9.5).abs() < 0.011);
}

/// Finding 5: a reply whose CRC is wrong reaches the client byte-exact (the device's bad CRC, no
/// pose rewritten from corrupted bytes), is in the serial log, counted, and makes no frame.
#[test]
fn bad_body_crc_reaches_the_client_byte_exact() {
    let good = bx_reply();
    let n = good.len();
    let mut wrong_crc = good.clone();
    wrong_crc[n - 1] ^= 0x5A;
    // One bit flipped inside the first tool's x (a pose the corrector would rewrite).
    let mut flipped_pose = good.clone();
    flipped_pose[9 + 16] ^= 0x01;
    for (k, reply) in [wrong_crc, flipped_pose].iter().enumerate() {
        for bytewise in [false, true] {
            let mut r = relay(Some(corrector()));
            let mut io = Mock::default();
            r.on_client_bytes(b"BX:080100EC\r", None, &mut io).unwrap();
            if bytewise {
                feed_bytewise(&mut r, reply, &mut io);
            } else {
                r.on_device_bytes(reply, Instant::now(), &mut io).unwrap();
            }
            assert_eq!(&io.client, reply, "case {k}: the device's bytes exactly");
            assert_eq!(
                &io.device_bytes_logged(),
                reply,
                "case {k}: in the serial log"
            );
            assert!(
                io.frames.is_empty(),
                "case {k}: no frame from corrupt bytes"
            );
            assert_eq!(r.stats().bad_crc_replies, 1);
        }
    }
    // The same reply with its CRC right is corrected (the test above would see a change).
    let mut r = relay(Some(corrector()));
    let mut io = Mock::default();
    r.on_client_bytes(b"BX:080100EC\r", None, &mut io).unwrap();
    r.on_device_bytes(&good, Instant::now(), &mut io).unwrap();
    assert_ne!(io.client, good);
    assert_eq!(io.frames.len(), 1);
}

#[test]
fn comm_switches_the_device_port_after_okay() {
    let mut r = relay(None);
    let mut io = Mock::default();
    r.on_client_bytes(b"COMM:500000048\r", Some(9600), &mut io)
        .unwrap();
    assert_eq!(io.device, b"COMM:500000048\r");
    assert!(io.bauds.is_empty(), "not before the OKAY");
    feed_bytewise(&mut r, b"OKAYA896\r", &mut io);
    assert_eq!(io.client, b"OKAYA896\r");
    assert_eq!(io.bauds, [115_200]);
    assert!(io.events.contains(&Event::BaudChanged {
        port: Port::Aurora,
        baud: 115_200
    }));
    // An ERROR would have left the rate alone.
    r.on_client_bytes(b"COMM 30000\r", Some(115_200), &mut io)
        .unwrap();
    feed_bytewise(&mut r, &ErrorReply(0x06).to_array(), &mut io);
    assert_eq!(io.bauds, [115_200]);
}

#[test]
fn comm_to_an_unsupported_rate_is_refused_with_error06() {
    let options = RelayOptions::default().with_device_bauds(vec![9600, 115_200]);
    let mut r = Relay::new(options, None, DEFAULT_BAUD);
    let mut io = Mock::default();
    r.on_client_bytes(b"COMM 60000\r", Some(9600), &mut io)
        .unwrap();
    assert!(io.device.is_empty(), "never forwarded");
    assert_eq!(io.client, ErrorReply(0x06).to_array());
    assert!(emcal_ndi::ascii_crc_ok(&io.client));
    assert_eq!(&io.client[..7], b"ERROR06");
    assert_eq!(r.stats().refused_comm, 1);
}

#[test]
fn error_reply_matches_the_device_form() {
    // ndi-protocol.md §1.2 lists ERROR01 with CRC 6BC2.
    assert_eq!(&ErrorReply(0x01).to_array(), b"ERROR016BC2\r");
}

#[test]
fn client_at_another_baud_is_not_heard() {
    let mut r = relay(None);
    let mut io = Mock::default();
    r.on_client_bytes(b"INIT:E3A5\r", Some(115_200), &mut io)
        .unwrap();
    assert!(io.device.is_empty());
    assert_eq!(r.stats().baud_mismatch_drops, 1);
    r.on_client_bytes(b"INIT:E3A5\r", Some(9600), &mut io)
        .unwrap();
    assert_eq!(io.device, b"INIT:E3A5\r");
}

#[test]
fn client_reset_at_115200_goes_comm_then_soft_reset_without_a_break() {
    let mut r = relay(None);
    let mut io = Mock::default();
    r.on_client_bytes(b"COMM:500000048\r", Some(9600), &mut io)
        .unwrap();
    feed_bytewise(&mut r, b"OKAYA896\r", &mut io);
    io.device.clear();
    io.client.clear();
    let t0 = Instant::now();
    r.on_client_break(t0, &mut io).unwrap();
    assert_eq!(io.client, RESET_REPLY, "answered locally");
    assert_eq!(io.device, encoded("COMM:00000"));
    // The client's INIT waits until the device is back.
    r.on_client_bytes(b"INIT:E3A5\r", Some(9600), &mut io)
        .unwrap();
    assert_eq!(io.device, encoded("COMM:00000"));
    feed_bytewise(&mut r, b"OKAYA896\r", &mut io);
    assert_eq!(io.bauds, [115_200, 9600]);
    let mut want = encoded("COMM:00000");
    want.extend(encoded("RESET:0"));
    assert_eq!(io.device, want);
    feed_bytewise(&mut r, b"OKAYA896\r", &mut io);
    want.extend_from_slice(b"INIT:E3A5\r");
    assert_eq!(io.device, want, "held INIT forwarded after the reset");
    assert_eq!(
        io.client, RESET_REPLY,
        "the proxy's own replies never reach the client"
    );
    assert_eq!(io.breaks, 0);
    assert!(r.restore.is_none());
    feed_bytewise(&mut r, b"OKAYA896\r", &mut io);
    assert_eq!(io.client, [RESET_REPLY, b"OKAYA896\r"].concat());
}

#[test]
fn silent_device_gets_a_break_only_after_the_gentle_steps() {
    let mut r = Relay::new(RelayOptions::default(), None, 115_200);
    let mut io = Mock::default();
    let t0 = Instant::now();
    r.on_client_break(t0, &mut io).unwrap();
    r.poll(t0 + Duration::from_millis(100), &mut io).unwrap();
    assert_eq!(io.breaks, 0, "not yet");
    let t1 = t0 + RESTORE_STEP_TIMEOUT;
    r.poll(t1, &mut io).unwrap();
    assert_eq!(io.breaks, 0, "RESET 0 comes second");
    let mut want = encoded("COMM:00000");
    want.extend(encoded("RESET:0"));
    assert_eq!(io.device, want);
    r.poll(t1 + RESTORE_STEP_TIMEOUT, &mut io).unwrap();
    assert_eq!(io.breaks, 1);
    assert_eq!(r.device_baud, 9600);
    feed_bytewise(&mut r, RESET_REPLY, &mut io);
    assert!(r.restore.is_none());
    assert_eq!(io.client, RESET_REPLY);
}

#[test]
fn unsolicited_reset_puts_the_device_port_back_to_9600() {
    let mut r = Relay::new(RelayOptions::default(), None, 115_200);
    let mut io = Mock::default();
    feed_bytewise(&mut r, RESET_REPLY, &mut io);
    assert_eq!(io.client, RESET_REPLY);
    assert_eq!(io.bauds, [9600]);
    assert!(
        io.events
            .contains(&Event::DeviceReset { port: Port::Aurora })
    );
}

#[test]
fn ver0_text_is_reported() {
    let mut r = relay(None);
    let mut io = Mock::default();
    r.on_client_bytes(b"VER:065EE\r", None, &mut io).unwrap();
    let text = b"Aurora\nNDI S/N: D4-04652\n";
    let mut reply = text.to_vec();
    reply.extend(format!("{:04X}\r", crc16(text)).bytes());
    feed_bytewise(&mut r, &reply, &mut io);
    assert_eq!(io.versions, ["Aurora\nNDI S/N: D4-04652\n"]);
}

#[test]
fn latency_quantiles() {
    let mut h = LatencyHistogram::default();
    for us in 1..=100u64 {
        h.add(Duration::from_micros(us));
    }
    assert_eq!(h.quantile(0.5), Some(Duration::from_micros(51)));
    assert_eq!(h.quantile(0.99), Some(Duration::from_micros(100)));
    assert_eq!(h.max(), Duration::from_micros(100));
    assert_eq!(LatencyHistogram::default().quantile(0.5), None);
}

#[test]
fn truncated_replies_are_not_logged() {
    for (cmd, reply) in [
        (&b"BX:080100EC\r"[..], bx_reply()),
        (&b"TX:0801C19B\r"[..], tx_reply()),
    ] {
        let mut r = relay(None);
        let mut io = Mock::default();
        r.on_client_bytes(cmd, None, &mut io).unwrap();
        // A reply whose declared length or CR comes late: nothing complete, nothing logged.
        feed_bytewise(&mut r, &reply[..reply.len() - 3], &mut io);
        assert!(io.frames.is_empty());
    }
}

fn encoded(body: &str) -> Vec<u8> {
    let mut v = body.as_bytes().to_vec();
    v.extend(format!("{:04X}\r", crc16(body.as_bytes())).bytes());
    v
}

#[test]
fn a_stalled_reply_does_not_hold_back_a_break() {
    let mut r = relay(None);
    let mut io = Mock::default();
    r.on_client_bytes(b"INIT:E3A5\r", None, &mut io).unwrap();
    assert!(r.device_busy(), "a reply is outstanding");
    r.last_activity = Some(Instant::now() - STALLED_REPLY);
    assert!(!r.device_busy(), "nothing moved for a second");
}

/// The corrected record the relay logs is exactly what offline correction of its raw record gives.
fn assert_log_matches_offline(r: &Relay, io: &Mock, c: &Corrector, tools: Vec<u8>) {
    let selection = Selection::new(tools);
    let mut stats = CorrectStats::default();
    for (raw, corrected) in &io.frames {
        let offline = correct_record(raw, c, &selection, &mut stats);
        assert_eq!(corrected.as_ref(), Some(&offline));
    }
    assert_eq!(r.stats().correction, stats);
}

#[test]
fn logged_corrections_equal_offline_correction_bit_for_bit() {
    let c = corrector();
    for tools in [vec![], vec![0x0B], vec![0x0A]] {
        let options = RelayOptions::default().with_selection(Selection::new(tools.clone()));
        let mut r = Relay::new(options, Some(c.clone()), DEFAULT_BAUD);
        let mut io = Mock::default();
        r.on_client_bytes(b"BX:080100EC\r", None, &mut io).unwrap();
        feed_bytewise(&mut r, &bx_reply(), &mut io);
        r.on_client_bytes(b"TX:0801C19B\r", None, &mut io).unwrap();
        r.on_device_bytes(&tx_reply(), Instant::now(), &mut io)
            .unwrap();
        assert_eq!(io.frames.len(), 2);
        assert_log_matches_offline(&r, &io, &c, tools);
    }
}

#[test]
fn more_than_16_tools_log_the_first_16_and_count_the_rest() {
    let valid = |handle: u8| BxHandle {
        handle,
        data: HandleData::Valid {
            q: [0.5, 0.5, -0.5, 0.5],
            t: [10.0, -20.0, -200.0 - f32::from(handle)],
            rms: 0.1,
            port_status: 0x31,
            frame: 5,
        },
    };
    let reply = BxReply {
        handles: (1..=18).map(valid).collect(),
        system_status: 0,
    }
    .to_bytes()
    .unwrap();
    let c = corrector();
    let mut r = relay(Some(c.clone()));
    let mut io = Mock::default();
    r.on_client_bytes(b"BX:080100EC\r", None, &mut io).unwrap();
    r.on_device_bytes(&reply, Instant::now(), &mut io).unwrap();
    assert_eq!(io.frames.len(), 1);
    assert_eq!(io.frames[0].0.len(), emcal_log::MAX_TOOLS);
    assert_eq!(r.stats().dropped_tools, 2);
    assert_log_matches_offline(&r, &io, &c, vec![]);
    // The wire carries all 18, each corrected.
    let sent = BxReply::decode(&io.client).unwrap();
    assert_eq!(sent.handles.len(), 18);
    let raw = BxReply::decode(&reply).unwrap();
    assert!(sent.handles.iter().zip(&raw.handles).all(|(a, b)| a != b));
    let _: ToolSample = io.frames[0].0.tools()[15];
}

/// A BX reply of one valid tool 0x0A at `t`, frame `frame`, and a missing 0x0B.
fn bx_at(t: [f32; 3], frame: u32) -> Vec<u8> {
    BxReply {
        handles: vec![
            BxHandle {
                handle: 0x0A,
                data: HandleData::Valid {
                    q: [0.5, 0.5, -0.5, 0.5],
                    t,
                    rms: 0.1,
                    port_status: 0x31,
                    frame,
                },
            },
            BxHandle {
                handle: 0x0B,
                data: HandleData::Missing {
                    port_status: 0x31,
                    frame,
                },
            },
        ],
        system_status: 0,
    }
    .to_bytes()
    .expect("encode BX")
}

#[test]
fn the_distortion_flag_changes_only_status_and_crc_while_the_alarm_lasts() {
    use crate::monitor::{MonitorOptions, Threshold};
    use emcal_log::{AlarmState, MonitorSpec};
    let threshold = Threshold {
        position_mm: 0.5,
        orientation_deg: 0.5,
    };
    let monitor = MonitorOptions::new(MonitorSpec::Fixed(0x0A), threshold);
    let make = |monitor: Option<MonitorOptions>, flag: bool| {
        let options = RelayOptions::default().with_monitor(monitor, flag);
        Relay::new(options, Some(corrector()), DEFAULT_BAUD)
    };
    let mut plain = make(None, false);
    let mut watched = make(Some(monitor), false);
    let mut flagged = make(Some(monitor), true);
    let (mut io_p, mut io_w, mut io_f) = (Mock::default(), Mock::default(), Mock::default());
    let mut flagged_replies = Vec::new();
    for k in 0..240u32 {
        // 3 s quiet, 2 s moved by 1 mm, then back.
        let moved = (120..160).contains(&k);
        let x = if moved { 11.0 } else { 10.0 };
        let reply = bx_at([x, -20.0, -200.0], 1000 + k);
        let mut outs = Vec::new();
        for (r, io) in [
            (&mut plain, &mut io_p),
            (&mut watched, &mut io_w),
            (&mut flagged, &mut io_f),
        ] {
            io.client.clear();
            r.on_client_bytes(b"BX 0801\r", None, io).unwrap();
            r.on_device_bytes(&reply, Instant::now(), io).unwrap();
            outs.push(io.client.clone());
        }
        // Without --flag-distortion no byte changes, alarm or not.
        assert_eq!(outs[0], outs[1], "reply {k}");
        let sent = BxReply::decode(&outs[2]).expect("a right CRC");
        let HandleData::Valid { port_status, .. } = sent.handles[0].data else {
            panic!("reply {k}: {sent:?}")
        };
        let differ: Vec<usize> = (0..outs[0].len())
            .filter(|&i| outs[0][i] != outs[2][i])
            .collect();
        if port_status & 0x80 != 0 {
            flagged_replies.push(k);
            // The status byte (6 header + count + handle + status + 28 pose + 4 rms) and the CRC.
            let n = outs[0].len();
            assert!(
                differ.iter().all(|&i| i == 6 + 3 + 28 + 4 || i >= n - 2),
                "{differ:?}"
            );
            assert!(matches!(
                sent.handles[1].data,
                HandleData::Missing {
                    port_status: 0x31,
                    ..
                }
            ));
        } else {
            assert!(differ.is_empty(), "reply {k}: {differ:?}");
        }
    }
    let states: Vec<AlarmState> = io_f
        .events
        .iter()
        .filter_map(|e| match e {
            Event::DistortionAlarm { state, .. } => Some(*state),
            _ => None,
        })
        .collect();
    assert_eq!(states, [AlarmState::Raised, AlarmState::Cleared]);
    assert_eq!(io_w.events.len(), 2);
    // Raised within 0.5 s of the move (20 frames at 40 Hz), flagged on every reply from then on,
    // cleared 1 s after the move ended (hysteresis).
    let (first, last) = (
        flagged_replies[0],
        flagged_replies[flagged_replies.len() - 1],
    );
    assert!((121..=140).contains(&first), "{first}");
    assert_eq!(flagged_replies.len() as u32, last - first + 1);
    assert!((200..=205).contains(&last), "{last}");
    assert_eq!(flagged.monitor().map(|m| m.raised()), Some(1));
}

/// A BX reply with a right header and body CRC around `body`.
fn bx_frame(body: &[u8]) -> Vec<u8> {
    let n = u16::try_from(body.len()).unwrap();
    let mut v = vec![0xC4, 0xA5];
    v.extend(n.to_le_bytes());
    v.extend(crc16(&v).to_le_bytes());
    v.extend(body);
    v.extend(crc16(body).to_le_bytes());
    v
}

#[test]
fn bx_with_another_reply_option_passes_through_byte_exact_and_is_counted() {
    // Option 0x0008 (tool marker positions, Polaris): after the status come markers, not a
    // transform, although they look like one (a unit quaternion and a point in the box).
    let mut body = vec![1u8, 0x0A, 0x01];
    for v in [1.0f32, 0.0, 0.0, 0.0, 10.0, -20.0, -200.0, 0.0, 0.0, 0.0] {
        body.extend(v.to_le_bytes());
    }
    body.extend([0u8; 2]);
    let reply = bx_frame(&body);
    for cmd in [
        &b"BX 0008\r"[..],
        b"BX 0009\r",
        b"bx:00031234\r",
        b"BX 0801x\r",
    ] {
        let mut r = relay(Some(corrector()));
        let mut io = Mock::default();
        r.on_client_bytes(cmd, None, &mut io).unwrap();
        feed_bytewise(&mut r, &reply, &mut io);
        assert_eq!(io.client, reply, "{:?}", String::from_utf8_lossy(cmd));
        assert!(io.frames.is_empty());
        assert_eq!(r.stats().other_layout_replies, 1);
        assert_eq!(r.stats().correction.corrected, 0);
    }
}

#[test]
fn reply_options_are_read_in_both_command_forms() {
    for (cmd, want) in [
        (&b"BX:080100EC\r"[..], Some(0x0801)),
        (b"BX 0801\r", Some(0x0801)),
        (b"BX:0008ABCD\r", Some(0x0008)),
        (b"BX 0003\r", Some(0x0003)),
        (b"BX\r", Some(0x0001)),
        (b"BX \r", Some(0x0001)),
        (b"BX:8F59\r", Some(0x0001)),
        (b"TX:0801C19B\r", Some(0x0801)),
        (b"BX 08\r", None),
    ] {
        assert_eq!(
            reply_option(cmd, 2),
            want,
            "{:?}",
            String::from_utf8_lossy(cmd)
        );
    }
}

#[test]
fn a_crlf_client_is_corrected_and_logged_on_every_command() {
    let mut r = relay(Some(corrector()));
    let mut io = Mock::default();
    for _ in 0..3 {
        r.on_client_bytes(b"BX:080100EC\r\n", None, &mut io)
            .unwrap();
        feed_bytewise(&mut r, &bx_reply(), &mut io);
    }
    assert_eq!(io.device, b"BX:080100EC\r\n".repeat(3)[..38].to_vec());
    assert_eq!(io.frames.len(), 3, "every reply logged");
    assert_eq!(r.stats().correction.corrected, 3);
}

#[test]
fn tx_with_data_after_disabled_is_logged_and_undecodable_replies_counted() {
    let mut r = relay(Some(corrector()));
    let mut io = Mock::default();
    r.on_client_bytes(b"TX:0801C19B\r", None, &mut io).unwrap();
    let good = tx_reply();
    let text = &good[..good.len() - 5];
    let extra = [b"010BDISABLED00000031\n", &text[2..]].concat();
    let mut with_disabled = extra.clone();
    with_disabled[1] = b'2';
    let reply = encoded(std::str::from_utf8(&with_disabled).unwrap());
    r.on_device_bytes(&reply, Instant::now(), &mut io).unwrap();
    assert_eq!(io.frames.len(), 1, "logged");
    assert_eq!(io.frames[0].0.len(), 2);
    assert_eq!(r.stats().correction.corrected, 1);
    // A BX whose handle status is unknown: forwarded, counted, not a frame.
    r.on_client_bytes(b"BX:080100EC\r", None, &mut io).unwrap();
    let reply = bx_frame(&[1, 0x0A, 0x08, 0, 0]);
    let before = io.client.len();
    r.on_device_bytes(&reply, Instant::now(), &mut io).unwrap();
    assert_eq!(&io.client[before..], &reply[..]);
    assert_eq!(io.frames.len(), 1);
    assert_eq!(r.stats().undecoded_replies, 1);
}

/// A correcting relay after `BX` and the first 20 bytes of its reply (cut inside the first pose:
/// all 20 held, none out).
fn cut_inside_the_first_pose() -> (Vec<u8>, Relay, Mock) {
    let reply = bx_reply();
    let mut r = relay(Some(corrector()));
    let mut io = Mock::default();
    r.on_client_bytes(b"BX:080100EC\r", None, &mut io).unwrap();
    r.on_device_bytes(&reply[..20], Instant::now(), &mut io)
        .unwrap();
    (reply, r, io)
}

/// Finding 1 (replaces the rewriter's `start_mid_reply_loses_nothing`, which asserted that held
/// bytes of a reply cut short went out in front of the next reply): they go out before the next
/// command, or once the device has been quiet for `HELD_FLUSH_QUIET`, never glued to a reply.
#[test]
fn held_bytes_of_a_reply_cut_short_go_out_before_the_next_command() {
    let (reply, mut r, mut io) = cut_inside_the_first_pose();
    assert!(io.client.is_empty());
    r.on_client_bytes(b"TX:0801C19B\r", None, &mut io).unwrap();
    assert_eq!(
        io.client,
        &reply[..20],
        "delivered before the command went out"
    );
    let tx = tx_reply();
    r.on_device_bytes(&tx, Instant::now(), &mut io).unwrap();
    assert_eq!(io.client.len(), 20 + tx.len());
    assert!(
        TxReply::decode(&io.client[20..]).is_ok(),
        "the TX reply stands alone"
    );
}

#[test]
fn held_bytes_of_a_reply_cut_short_go_out_when_the_device_goes_quiet() {
    let reply = bx_reply();
    let mut r = relay(Some(corrector()));
    let mut io = Mock::default();
    r.on_client_bytes(b"BX:080100EC\r", None, &mut io).unwrap();
    let at = Instant::now();
    r.on_device_bytes(&reply[..20], at, &mut io).unwrap();
    assert_eq!(r.deadline(), Some(at + HELD_FLUSH_QUIET));
    r.poll(at + HELD_FLUSH_QUIET / 2, &mut io).unwrap();
    assert!(io.client.is_empty(), "a short pause inside a reply holds");
    r.poll(at + HELD_FLUSH_QUIET, &mut io).unwrap();
    assert_eq!(io.client, &reply[..20], "quiet: delivered unchanged");
    assert_eq!(r.deadline(), None);
    // The rest, if it comes late, passes unchanged.
    r.on_device_bytes(&reply[20..], Instant::now(), &mut io)
        .unwrap();
    assert_eq!(io.client, reply);
    // And is logged: its raw record as decoded.
    assert_eq!(io.frames.len(), 1, "logged");
    let (raw, _) = crate::records::bx_record(
        io.frames[0].0.log_time,
        &BxReply::decode(&reply).unwrap().handles,
    );
    assert_eq!(io.frames[0].0, raw);
}

/// The client closes in the middle of a reply and a new one opens: the old reply's held bytes
/// are not handed to the new client (a closed port reads nothing); after the device is reopened
/// they are kept and delivered (the same client is still there).
#[test]
fn held_bytes_go_to_the_client_that_was_waiting_for_them_only() {
    let (reply, mut r, mut io) = cut_inside_the_first_pose();
    r.client_changed();
    assert_eq!(r.deadline(), None, "nothing held for the new client");
    r.on_client_bytes(b"TX:0801C19B\r", None, &mut io).unwrap();
    assert!(io.client.is_empty(), "{:?}", reply.len());
    // The device vanishes inside a reply and is reopened: the bytes wait for the next command.
    let (reply, mut r, mut io) = cut_inside_the_first_pose();
    r.device_reopened(DEFAULT_BAUD);
    r.on_client_bytes(b"TX:0801C19B\r", None, &mut io).unwrap();
    assert_eq!(io.client, &reply[..20]);
}

/// The wire position of tool 0A in the relay's reply to a BX whose tool is at `x` (frame `k`).
fn wire_position(r: &mut Relay, io: &mut Mock, x: f32, k: u32) -> [f32; 3] {
    r.on_client_bytes(b"BX:080100EC\r", None, io).unwrap();
    let before = io.client.len();
    r.on_device_bytes(&bx_at([x, 0.0, -250.0], k), Instant::now(), io)
        .unwrap();
    let reply = BxReply::decode(&io.client[before..]).expect("a right CRC");
    match reply.handles[0].data {
        HandleData::Valid { t, .. } => t,
        _ => panic!("valid"),
    }
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    (0..3).map(|i| (b[i] - a[i]).powi(2)).sum::<f32>().sqrt()
}

/// Finding 11: a tool crossing the box's face moves continuously on the wire (steps of 0.05 mm in,
/// no step over 0.1 mm out), the frames in the margin outside the face are logged corrected and
/// `tapered` (no reason), and the log equals offline `emcal correct` of the raw records.
#[test]
fn crossing_the_box_face_is_continuous_on_the_wire_and_equals_offline_correction() {
    let c = corrector();
    let mut r = relay(Some(c.clone()));
    let mut io = Mock::default();
    // From 10 mm inside the face x = 300 to 20 mm outside it.
    let wire: Vec<[f32; 3]> = (0..600u32)
        .map(|k| wire_position(&mut r, &mut io, 290.0 + 0.05 * k as f32, k))
        .collect();
    let step = wire
        .windows(2)
        .map(|w| distance(w[0], w[1]))
        .fold(0.0f32, f32::max);
    assert!(step < 0.1, "a step of {step} mm on the wire");
    let tools: Vec<_> = io
        .frames
        .iter()
        .map(|(_, c)| c.as_ref().expect("corrected").tools()[0])
        .collect();
    let reasons: Vec<Option<Reason>> = tools.iter().map(|t| t.reason).collect();
    assert_eq!(reasons[0], None, "corrected inside");
    assert!(!tools[0].tapered, "whole inside");
    let tapered: Vec<_> = tools.iter().filter(|t| t.tapered).collect();
    assert!(!tapered.is_empty());
    assert!(
        tapered
            .iter()
            .all(|t| t.corrected == Some(true) && t.reason.is_none()),
        "a tapered tool is corrected and has no reason"
    );
    assert_eq!(
        reasons[599],
        Some(Reason::OutsideBox),
        "raw beyond the margin"
    );
    assert!(r.stats().correction.tapered > 0);
    assert_log_matches_offline(&r, &io, &c, vec![]);
    // Without the taper the wire jumps by the whole correction at the face.
    let mut r = relay(Some(c.with_edge_taper(0.0)));
    let mut io = Mock::default();
    let a = wire_position(&mut r, &mut io, 290.0 + 0.05 * 199.0, 199);
    let b = wire_position(&mut r, &mut io, 290.0 + 0.05 * 201.0, 201);
    assert!(distance(a, b) > 1.0, "{a:?} {b:?}");
}
