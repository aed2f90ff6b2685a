use std::time::Duration;

use super::mock::{MockEvent, MockTransport};
use super::requests::*;
use super::*;
use crate::CommSettings;
use crate::codec::Reply;
use crate::codec::bx::{BxHandle, BxReply as BxData, HandleData};
use crate::codec::okay::{ErrorReply, Okay, Warning};
use crate::codec::phsr::{Phsr as PhsrData, PhsrEntry};
use crate::codec::ver::Ver as VerText;

fn okay() -> Vec<u8> {
    Okay.to_bytes().unwrap()
}

fn quick() -> ClientOptions {
    ClientOptions::default()
        .with_timeout(Duration::from_millis(40))
        .with_probe_timeout(Duration::from_millis(20))
        .with_reset_timeout(Duration::from_millis(60))
}

fn encoded<R: Request>(r: &R) -> Vec<u8> {
    let mut out = Vec::new();
    r.encode(&mut out);
    out
}

fn text_reply(text: &str) -> Vec<u8> {
    format!("{text}{:04X}\r", crate::crc16(text.as_bytes())).into_bytes()
}

fn phsr(handles: &[u8]) -> Vec<u8> {
    PhsrData(
        handles
            .iter()
            .map(|&handle| PhsrEntry {
                handle,
                status: 0x01,
            })
            .collect(),
    )
    .to_bytes()
    .unwrap()
}

#[test]
fn requests_encode_with_their_crc() {
    // The values of ndi-protocol.md and command.rs's tests.
    assert_eq!(encoded(&Init), b"INIT:E3A5\r");
    assert_eq!(encoded(&Ver(0)), b"VER:065EE\r");
    assert_eq!(encoded(&Phsr(2)), b"PHSR:02E17E\r");
    assert_eq!(encoded(&Tstart(None)), b"TSTART:5423\r");
    assert_eq!(encoded(&Tstop), b"TSTOP:2C14\r");
    assert_eq!(encoded(&Bx(0x0801)), b"BX:080100EC\r");
    assert_eq!(encoded(&Tx(0x0801)), b"TX:0801C19B\r");
    let fast = CommSettings {
        baud: crate::Baud::from_bits_per_second(115_200).unwrap(),
        ..CommSettings::default()
    };
    assert_eq!(encoded(&Comm(fast)), b"COMM:500000048\r");
    assert_eq!(encoded(&Comm(CommSettings::default())), b"COMM:000000084\r");
    for (r, text) in [
        (encoded(&Pinit(0x0A)), "PINIT:0A"),
        (
            encoded(&Pena {
                handle: 0x0A,
                priority: Priority::Dynamic,
            }),
            "PENA:0AD",
        ),
        (encoded(&Phrq), "PHRQ:*********1****"),
        (
            encoded(&Phinf {
                handle: 1,
                options: 0x0025,
            }),
            "PHINF:010025",
        ),
        (encoded(&Reset { hard: true }), "RESET:1"),
        (encoded(&Beep(2)), "BEEP:2"),
        (encoded(&ApiRev), "APIREV:"),
    ] {
        let parsed = crate::parse_command(&r).unwrap();
        assert!(parsed.check_crc().is_ok(), "{text}");
        assert!(r.starts_with(text.as_bytes()), "{text}");
    }
    let pvwr = encoded(&Pvwr {
        handle: 1,
        address: 0x40,
        data: [0xAB; 64],
    });
    // PVWR:, handle, address, 128 hex digits, CRC, CR.
    assert_eq!(pvwr.len(), 5 + 2 + 4 + 128 + 4 + 1);
    assert!(pvwr.starts_with(b"PVWR:010040ABAB"));
}

#[test]
fn a_reply_in_pieces_is_assembled() {
    let text = VerText("Aurora\nNDI S/N: P6-00001\n".into())
        .to_bytes()
        .unwrap();
    let mut mock = MockTransport::new();
    let pieces: Vec<&[u8]> = text.chunks(3).collect();
    mock.expect_request(&Ver(0), &pieces);
    let mut client = Client::new(&mut mock, quick());
    let ver = client.send(&Ver(0)).unwrap();
    assert_eq!(ver.serial_number(), Some("P6-00001"));
    drop(client);
    assert!(mock.is_done());
}

#[test]
fn stale_input_is_discarded_before_a_command() {
    let mut mock = MockTransport::new();
    mock.stale(b"RESETBE6F\r\x00\xFFjunk\r");
    mock.expect_request(&Init, &[&okay()]);
    let mut client = Client::new(&mut mock, quick());
    assert_eq!(client.send(&Init).unwrap(), Ack::Okay);
    drop(client);
    assert!(mock.events().contains(&MockEvent::ClearInput));
}

#[test]
fn junk_before_a_binary_reply_is_an_error_naming_the_command() {
    let reply = BxData {
        handles: vec![BxHandle {
            handle: 0x0A,
            data: HandleData::Missing {
                port_status: 0x31,
                frame: 7,
            },
        }],
        system_status: 0,
    }
    .to_bytes()
    .unwrap();
    let mut mock = MockTransport::new();
    let mut junky = b"\x00\x13noise\r".to_vec();
    junky.extend_from_slice(&reply);
    mock.answer_any(&[&junky]);
    let mut client = Client::new(&mut mock, quick());
    let e = client.send(&Bx(0x0801)).unwrap_err();
    assert!(matches!(e, ClientError::BadCrc { .. }), "{e}");
    assert!(e.to_string().contains("BX 0801"), "{e}");
    // A clean one decodes, with its arrival time.
    drop(client);
    let mut mock = MockTransport::new();
    mock.answer_any(&[&reply[..5], &reply[5..]]);
    let mut client = Client::new(&mut mock, quick());
    let got = client.bx().unwrap();
    assert_eq!(got.reply.handles[0].handle, 0x0A);
    assert!(got.log_time > 0);
}

#[test]
fn a_bad_crc_is_reported() {
    let mut mock = MockTransport::new();
    mock.answer_any(&[b"OKAYA897\r"]);
    let mut client = Client::new(&mut mock, quick());
    let e = client.send(&Pinit(0x0A)).unwrap_err();
    assert!(matches!(e, ClientError::BadCrc { .. }), "{e}");
    assert!(e.to_string().contains("PINIT 0A"), "{e}");
}

#[test]
fn device_errors_carry_their_code_and_text() {
    let mut mock = MockTransport::new();
    mock.answer_any(&[&ErrorReply(0x13).to_bytes().unwrap()]);
    let mut client = Client::new(&mut mock, quick());
    let e = client.send(&Pinit(0x0A)).unwrap_err();
    assert_eq!(e.device_code(), Some(0x13));
    let text = e.to_string();
    assert!(
        text.contains("PINIT 0A") && text.contains("ERROR13"),
        "{text}"
    );
    assert!(text.contains("tool definition"), "{text}");
}

#[test]
fn warnings_are_accepted() {
    let mut mock = MockTransport::new();
    mock.answer_any(&[&Warning(0x02).to_bytes().unwrap()]);
    let mut client = Client::new(&mut mock, quick());
    assert_eq!(client.send(&Tstart(None)).unwrap(), Ack::Warning(0x02));
    assert_eq!(client.take_warnings(), [("TSTART".to_owned(), 0x02)]);
    assert!(client.take_warnings().is_empty());
}

#[test]
fn silence_is_a_timeout_with_the_bytes_received() {
    let mut mock = MockTransport::new();
    mock.answer_any(&[b"OKA"]);
    let mut client = Client::new(&mut mock, quick());
    let e = client.send(&Init).unwrap_err();
    match e {
        ClientError::Timeout {
            ref command,
            received,
            waited,
        } => {
            assert_eq!(command, "INIT");
            assert_eq!(received, 3);
            assert!(waited >= Duration::from_millis(40));
        }
        other => panic!("{other}"),
    }
}

#[test]
fn a_reset_instead_of_a_reply_is_an_error_and_the_port_goes_back_to_9600() {
    let mut mock = MockTransport::new();
    mock.answer_any(&[crate::RESET_REPLY]);
    let mut client = Client::new(&mut mock, quick());
    client.set_port_baud(115_200).unwrap();
    let e = client.send(&Ver(0)).unwrap_err();
    assert!(matches!(e, ClientError::Reset { .. }), "{e}");
    assert_eq!(client.baud(), 9600);
    // But it is the reply of `RESET 1`.
    drop(client);
    let mut mock = MockTransport::new();
    mock.answer_any(&[crate::RESET_REPLY]);
    let mut client = Client::new(&mut mock, quick());
    assert_eq!(
        client.send(&Reset { hard: true }).unwrap(),
        ResetReply::Hard
    );
}

#[test]
fn a_reply_that_does_not_decode_is_malformed() {
    let mut mock = MockTransport::new();
    mock.answer_any(&[&okay()]);
    let mut client = Client::new(&mut mock, quick());
    let e = client.send(&Phrq).unwrap_err();
    assert!(matches!(e, ClientError::Malformed { .. }), "{e}");
}

#[test]
fn connect_probes_the_rates_then_switches() {
    let mut mock = MockTransport::new();
    // Silent at 9600 and at the rate asked for, answers at 115200 (left there by a previous
    // session).
    mock.expect_request(&Init, &[]);
    mock.expect_request(&Init, &[]);
    mock.expect_request(&Init, &[&okay()]);
    let fast = CommSettings {
        baud: crate::Baud::from_bits_per_second(230_400).unwrap(),
        ..CommSettings::default()
    };
    mock.expect_request(&Comm(fast), &[&okay()]);
    let mut client = Client::new(&mut mock, quick().with_baud(230_400));
    client.connect().unwrap();
    assert_eq!(client.baud(), 230_400);
    // Closing returns the device to 9600.
    mock_close(client);
    let bauds: Vec<u32> = mock
        .events()
        .iter()
        .filter_map(|e| match e {
            MockEvent::Baud(b) => Some(*b),
            _ => None,
        })
        .collect();
    assert_eq!(bauds, [9600, 230_400, 115_200, 230_400, 9600]);
    assert!(
        mock.events()
            .contains(&MockEvent::Sleep(session::COMM_SETTLE))
    );
    let last = mock.written().last().cloned().unwrap();
    assert_eq!(last, encoded(&Comm(CommSettings::default())));
}

fn mock_close(mut client: Client<&mut MockTransport>) {
    client.transport_mut().answer_any(&[&okay()]);
    client.close().unwrap();
}

#[test]
fn connect_falls_back_to_a_break() {
    let mut mock = MockTransport::new();
    for _ in 0..7 {
        mock.answer_any(&[]);
    }
    mock.expect_break(&[b"RESETBE6F\r"]);
    mock.expect_request(&Init, &[&okay()]);
    let mut client = Client::new(&mut mock, quick().with_baud(9600));
    client.connect().unwrap();
    drop(client);
    assert!(mock.events().contains(&MockEvent::Break));
    assert!(mock.is_done());
}

#[test]
fn a_device_left_tracking_is_stopped() {
    let mut mock = MockTransport::new();
    mock.expect_request(&Init, &[&ErrorReply(0x0C).to_bytes().unwrap()]);
    mock.expect_request(&Tstop, &[&okay()]);
    mock.expect_request(&Init, &[&okay()]);
    let mut client = Client::new(&mut mock, quick().with_baud(9600));
    client.connect().unwrap();
    drop(client);
    assert!(mock.is_done());
}

#[test]
fn tools_are_initialised_loaded_and_enabled() {
    let mut mock = MockTransport::new();
    // Wired: 0A, then its second channel 0B appears initialised.
    mock.expect_request(&Phsr(2), &[&phsr(&[0x0A])]);
    mock.expect_request(&Pinit(0x0A), &[&okay()]);
    mock.expect_request(&Phsr(2), &[&phsr(&[])]);
    // Passive: 70 bytes are two PVWR blocks.
    mock.expect_request(&Phrq, &[&text_reply("01")]);
    let rom: Vec<u8> = (0..70).collect();
    let mut first = [0u8; 64];
    first.copy_from_slice(&rom[..64]);
    let mut second = [0u8; 64];
    second[..6].copy_from_slice(&rom[64..]);
    mock.expect_request(
        &Pvwr {
            handle: 1,
            address: 0,
            data: first,
        },
        &[&okay()],
    );
    mock.expect_request(
        &Pvwr {
            handle: 1,
            address: 64,
            data: second,
        },
        &[&okay()],
    );
    mock.expect_request(&Pinit(1), &[&okay()]);
    mock.expect_request(&Phsr(3), &[&phsr(&[0x0A, 0x0B])]);
    mock.expect_request(
        &Pena {
            handle: 0x0A,
            priority: Priority::Dynamic,
        },
        &[&okay()],
    );
    mock.expect_request(&Phsr(4), &[&phsr(&[0x0A, 0x0C])]);
    mock.expect_request(&Pdis(0x0C), &[&okay()]);
    let mut client = Client::new(&mut mock, quick());
    assert_eq!(client.init_wired_tools().unwrap(), [0x0A]);
    assert_eq!(client.load_passive_tool(&rom).unwrap(), 1);
    assert_eq!(client.enable_tools(|h| h == 0x0A).unwrap(), [0x0A]);
    assert!(client.load_passive_tool(&[]).is_err());
    drop(client);
    assert!(mock.is_done());
}
