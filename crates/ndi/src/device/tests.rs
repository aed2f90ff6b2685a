//! Scripted sessions against the virtual device.

use std::time::Duration;

use super::*;
use crate::{Baud, crc16, encode_command};

fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

/// `text` + CRC + CR, computed independently of the device.
fn ascii(text: &str) -> Vec<u8> {
    let mut v = text.as_bytes().to_vec();
    v.extend_from_slice(format!("{:04X}\r", crc16(text.as_bytes())).as_bytes());
    v
}

fn cmd(name: &str, params: &str) -> Vec<u8> {
    encode_command(name, params, true)
}

/// A source that counts its calls and moves each sensor along x with the frame number.
#[derive(Debug, Default)]
struct Recorder {
    calls: Vec<(SensorId, u32, Duration)>,
    out_of_volume: bool,
    partial: bool,
    missing: bool,
}

impl ToolSource for Recorder {
    fn sample(&mut self, sensor: SensorId, frame: u32, t: Duration) -> Reading {
        self.calls.push((sensor, frame, t));
        if self.missing {
            return Reading::Missing;
        }
        let s = 0.5f64.sqrt();
        Reading::Valid {
            q: [s, 0.0, s, 0.0],
            t: [
                f64::from(frame) * 0.123_456 + f64::from(sensor.port),
                -12.345_678 * f64::from(sensor.channel + 1),
                -250.004_9,
            ],
            rms: 0.123_45,
            out_of_volume: self.out_of_volume,
            partially_out_of_volume: self.partial,
        }
    }
}

fn six(serial: u32) -> Tool {
    Tool::SixDof(ToolIdentity::six_dof(serial))
}

fn dual() -> Tool {
    Tool::DualFiveDof(ToolIdentity::five_dof(0x100), ToolIdentity::five_dof(0x101))
}

/// Aurora with a 6DOF tool on port 1 and a dual-5DOF tool on port 2 (as in the SKS test).
fn aurora() -> VirtualDevice<Recorder> {
    let config = DeviceConfig::aurora()
        .with_port(PortConfig::new(1, six(0x3A1F_0001)))
        .with_port(PortConfig::new(2, dual()));
    VirtualDevice::new(config, Recorder::default()).unwrap()
}

fn send<S: ToolSource>(d: &mut VirtualDevice<S>, bytes: &[u8], now: Duration) -> Vec<u8> {
    d.on_command_bytes(bytes, now).reply
}

/// Minimal independent BX parser for the tests: (handle, status, pose, port status, frame), system status.
type BxHandle = (u8, u8, Option<[f32; 8]>, Option<(u32, u32)>);
fn parse_bx(bytes: &[u8]) -> (Vec<BxHandle>, u16) {
    assert_eq!(&bytes[..2], &[0xC4, 0xA5]);
    let len = usize::from(u16::from_le_bytes([bytes[2], bytes[3]]));
    assert_eq!(bytes.len(), len + 8, "BX length");
    assert_eq!(crc16(&bytes[..4]), u16::from_le_bytes([bytes[4], bytes[5]]));
    let body = &bytes[6..6 + len];
    assert_eq!(
        crc16(body),
        u16::from_le_bytes([bytes[6 + len], bytes[7 + len]])
    );
    let n = usize::from(body[0]);
    let mut i = 1;
    let mut out = Vec::new();
    let u32_at = |i: usize| u32::from_le_bytes([body[i], body[i + 1], body[i + 2], body[i + 3]]);
    for _ in 0..n {
        let (h, st) = (body[i], body[i + 1]);
        i += 2;
        let mut pose = None;
        let mut tail = None;
        if st == 1 {
            let mut p = [0f32; 8];
            for (k, v) in p.iter_mut().enumerate() {
                *v = f32::from_le_bytes([
                    body[i + 4 * k],
                    body[i + 4 * k + 1],
                    body[i + 4 * k + 2],
                    body[i + 4 * k + 3],
                ]);
            }
            pose = Some(p);
            i += 32;
        }
        if st != 4 {
            tail = Some((u32_at(i), u32_at(i + 4)));
            i += 8;
        }
        out.push((h, st, pose, tail));
    }
    let sys = u16::from_le_bytes([body[i], body[i + 1]]);
    assert_eq!(i + 2, len);
    (out, sys)
}

/// Brings a device through INIT, PHSR/PINIT loop, PHSR 03, PENA of every handle.
fn setup_and_enable<S: ToolSource>(d: &mut VirtualDevice<S>, now: Duration) -> Vec<u8> {
    assert_eq!(send(d, b"INIT:E3A5\r", now), ascii("OKAY"));
    loop {
        let r = send(d, &cmd("PHSR", "02"), now);
        let text = std::str::from_utf8(&r[..r.len() - 5]).unwrap().to_string();
        let n = usize::from_str_radix(&text[..2], 16).unwrap();
        if n == 0 {
            break;
        }
        for i in 0..n {
            let h = &text[2 + 5 * i..4 + 5 * i];
            assert_eq!(send(d, &cmd("PINIT", h), now), ascii("OKAY"));
        }
    }
    let r = send(d, &cmd("PHSR", "03"), now);
    let text = std::str::from_utf8(&r[..r.len() - 5]).unwrap().to_string();
    let n = usize::from_str_radix(&text[..2], 16).unwrap();
    let mut handles = Vec::new();
    for i in 0..n {
        let h = &text[2 + 5 * i..4 + 5 * i];
        assert_eq!(send(d, &cmd("PENA", &format!("{h}D")), now), ascii("OKAY"));
        handles.push(u8::from_str_radix(h, 16).unwrap());
    }
    handles
}

#[test]
fn scikit_surgery_startup_bytes() {
    let mut d = aurora();
    let t0 = ms(1000);
    // Probe.
    assert_eq!(send(&mut d, b"INIT:E3A5\r", t0), b"OKAYA896\r");
    assert_eq!(
        send(&mut d, b"GETINFO:Features.Firmware.Version0492\r", t0),
        b"ERROR016BC2\r"
    );
    let ver = send(&mut d, b"VER:065EE\r", t0);
    assert!(ver.len() >= 7);
    // Session.
    assert_eq!(send(&mut d, b"INIT:E3A5\r", t0), b"OKAYA896\r");
    let out = d.on_command_bytes(b"COMM:500000048\r", t0);
    assert_eq!(out.reply, b"OKAYA896\r");
    assert_eq!(
        out.effects,
        vec![Effect::CommChange {
            settings: CommSettings {
                baud: Baud::B115200,
                ..CommSettings::default()
            },
            after_reply: true
        }]
    );
    assert_eq!(d.comm().baud, Baud::B115200);
    // The client switches its port; the device keeps answering.
    d.set_client_line(Some(d.comm()));
    assert_eq!(send(&mut d, b"PHSR:02E17E\r", t0), b"020A0010B001C53E\r");
    assert_eq!(send(&mut d, b"PINIT:0a0DEA\r", t0), b"OKAYA896\r");
    assert_eq!(send(&mut d, b"PINIT:0b0CAA\r", t0), b"OKAYA896\r");
    // The next PHSR assigns the dual port's channel 1 (0C), already initialised: not in PHSR 02.
    assert_eq!(send(&mut d, b"PHSR:02E17E\r", t0), b"001414\r");
    assert_eq!(send(&mut d, b"PHSR:02E17E\r", t0), b"001414\r");
    assert_eq!(
        d.handles(),
        vec![
            (
                0x0A,
                SensorId {
                    port: 1,
                    channel: 0
                }
            ),
            (
                0x0B,
                SensorId {
                    port: 2,
                    channel: 0
                }
            ),
            (
                0x0C,
                SensorId {
                    port: 2,
                    channel: 1
                }
            ),
        ]
    );
    // SKS re-initialises the handles it knows.
    assert_eq!(send(&mut d, b"PINIT:0a0DEA\r", t0), b"OKAYA896\r");
    assert_eq!(send(&mut d, b"PINIT:0b0CAA\r", t0), b"OKAYA896\r");
    assert_eq!(
        send(&mut d, b"PHSR:0321BF\r", t0),
        ascii("030A0110B0110C011")
    );
    assert_eq!(send(&mut d, b"PENA:0aD6D07\r", t0), b"OKAYA896\r");
    assert_eq!(send(&mut d, b"PENA:0bD9D07\r", t0), b"OKAYA896\r");
    assert_eq!(send(&mut d, &cmd("PENA", "0cD"), t0), b"OKAYA896\r");
    assert_eq!(send(&mut d, b"PHSR:0321BF\r", t0), b"001414\r");
    assert_eq!(
        send(&mut d, &cmd("PHSR", "04"), t0),
        ascii("030A0310B0310C031")
    );
    for _ in 0..2 {
        let ver = send(&mut d, b"VER:065EE\r", t0);
        let text = std::str::from_utf8(&ver).unwrap();
        assert!(text.contains("\nFreeze Tag: AURORA Rev 008\n"), "{text}");
        assert!(text.contains("\nNDI S/N: D4-04652\n"));
        assert_eq!(ver, ascii(&d.config().ver0));
    }
    assert_eq!(send(&mut d, b"TSTART:5423\r", t0), b"OKAYA896\r");
    let out = d.on_command_bytes(b"BX:080100EC\r", t0 + ms(30));
    let (handles, sys) = parse_bx(&out.reply);
    assert_eq!(sys, 0);
    assert_eq!(handles.len(), 3);
    for (i, (h, st, pose, tail)) in handles.iter().enumerate() {
        assert_eq!(*h, [0x0A, 0x0B, 0x0C][i]);
        assert_eq!(*st, 1);
        assert_eq!(tail.unwrap().0, 0x31);
        let p = pose.unwrap();
        assert!((p[0] - 0.5f32.sqrt()).abs() < 1e-6);
        // 5DOF sensors report indicator 0.
        assert_eq!(p[7], if i == 0 { 0.123_45 } else { 0.0 });
    }
    let frame = handles[0].3.unwrap().1;
    assert_eq!(out.sent.len(), 3);
    assert_eq!(out.sent[0].frame, frame);
    // TX of the same frame reports the same pose (one sample per sensor and frame).
    let calls_before = d.source().calls.len();
    let tx = send(&mut d, b"TX:0801C19B\r", t0 + ms(40));
    assert_eq!(d.source().calls.len(), calls_before);
    let text = std::str::from_utf8(&tx).unwrap();
    assert!(text.starts_with("030A+07071+00000+07071+00000"), "{text}");
    assert!(
        text.contains(&format!("0000003100{frame:06X}\n0B")),
        "{text}"
    );
    assert!(text.ends_with(&format!("0000{:04X}\r", crc16(&tx[..tx.len() - 5]))));
    assert_eq!(send(&mut d, b"TSTOP:2C14\r", t0 + ms(50)), b"OKAYA896\r");
    assert!(!d.is_tracking());
}

#[test]
fn worked_reply_examples() {
    let mut d = aurora();
    assert_eq!(send(&mut d, b"APIREV \r", ms(0)), b"D.001.00450D4\r");
    assert_eq!(send(&mut d, b"VER 5\r", ms(0)), b"0061994\r");
    assert_eq!(send(&mut d, b"BEEP 1\r", ms(0)), b"1D4C1\r");
    assert_eq!(send(&mut d, b"ECHO Hello\r", ms(0)), ascii("Hello"));
    assert_eq!(
        send(&mut d, &cmd("VER", "4"), ms(0)),
        ascii("Rev 008.000\n")
    );
    assert_eq!(send(&mut d, &cmd("VER", "3"), ms(0)), ascii("ERROR23"));
    assert_eq!(send(&mut d, b"FOO:\r", ms(0)), ascii("ERROR04"));
    assert_eq!(send(&mut d, b"FOO \r", ms(0)), b"ERROR016BC2\r");
    assert_eq!(send(&mut d, b"BEEP 0\r", ms(0)), ascii("ERROR23"));
    assert_eq!(send(&mut d, b"BEEP\r", ms(0)), ascii("ERROR07"));
}

#[test]
fn every_comm_rate_and_bad_parameters() {
    for baud in Baud::ALL {
        let mut d = aurora();
        let params = format!("{}0000", char::from(baud.code()));
        let out = d.on_command_bytes(&cmd("COMM", &params), ms(0));
        assert_eq!(out.reply, b"OKAYA896\r", "{params}");
        match out.effects.as_slice() {
            [
                Effect::CommChange {
                    settings,
                    after_reply: true,
                },
            ] => {
                assert_eq!(settings.baud.bits_per_second(), baud.bits_per_second());
            }
            e => panic!("{e:?}"),
        }
        // Lower-case code and space form.
        let mut d = aurora();
        let params = params.to_ascii_lowercase();
        assert_eq!(
            send(&mut d, format!("comm {params}\r").as_bytes(), ms(0)),
            b"OKAYA896\r"
        );
        assert_eq!(d.comm().baud, baud);
    }
    let mut d = aurora();
    for bad in [
        "90000", "52000", "50300", "50020", "50002", "5000", "500000", "",
    ] {
        assert_eq!(
            send(&mut d, &cmd("COMM", bad), ms(0)),
            ascii("ERROR06"),
            "{bad:?}"
        );
    }
    assert_eq!(d.comm(), CommSettings::default());
    // Data bits, parity, stop bits and handshake are all kept.
    let out = d.on_command_bytes(&cmd("COMM", "41211"), ms(0));
    assert_eq!(out.reply, b"OKAYA896\r");
    assert_eq!(d.comm().to_params(), "41211");
}

#[test]
fn mismatched_line_is_garbage_until_reset() {
    let mut d = aurora();
    assert_eq!(send(&mut d, b"COMM:500000048\r", ms(0)), b"OKAYA896\r");
    // A second client opens the port at 9600: the device hears garbage and stays silent.
    d.set_client_line(Some(CommSettings::default()));
    assert!(!d.line_matches());
    assert!(d.on_command_bytes(b"INIT:E3A5\r", ms(10)).is_empty());
    // The break resets the device to 9600; now it answers.
    let out = d.on_break(ms(20));
    assert_eq!(out.reply, b"RESETBE6F\r");
    assert!(out.effects.contains(&Effect::Reset { hard: true }));
    assert!(d.line_matches());
    assert_eq!(send(&mut d, b"INIT:E3A5\r", ms(30)), b"OKAYA896\r");
}

#[test]
fn comm_then_more_bytes_in_one_chunk_at_old_rate_are_lost() {
    let mut d = aurora();
    d.set_client_line(Some(CommSettings::default()));
    let mut bytes = b"COMM:500000048\r".to_vec();
    bytes.extend_from_slice(b"INIT:E3A5\r");
    assert_eq!(send(&mut d, &bytes, ms(0)), b"OKAYA896\r");
}

#[test]
fn error_paths() {
    let mut d = aurora();
    // Bad CRC, answered with a correct CRC of its own.
    assert_eq!(send(&mut d, b"INIT:E3A6\r", ms(0)), ascii("ERROR04"));
    assert_eq!(send(&mut d, b"PHSR:02\r", ms(0)), ascii("ERROR04"));
    // Before INIT.
    assert_eq!(send(&mut d, b"PHSR:02E17E\r", ms(0)), ascii("ERROR10"));
    assert_eq!(send(&mut d, b"BX:080100EC\r", ms(0)), ascii("ERROR10"));
    assert_eq!(send(&mut d, b"INIT:E3A5\r", ms(0)), b"OKAYA896\r");
    // BX/TX before TSTART.
    assert_eq!(send(&mut d, b"BX:080100EC\r", ms(0)), b"ERROR0C4E42\r");
    assert_eq!(send(&mut d, b"TX:0801C19B\r", ms(0)), b"ERROR0C4E42\r");
    // Unknown handles.
    assert_eq!(send(&mut d, &cmd("PINIT", "0a"), ms(0)), ascii("ERROR08"));
    assert_eq!(
        send(&mut d, &cmd("PHINF", "0a0001"), ms(0)),
        ascii("ERROR08")
    );
    send(&mut d, &cmd("PHSR", "00"), ms(0));
    assert_eq!(send(&mut d, &cmd("PINIT", "ff"), ms(0)), ascii("ERROR08"));
    assert_eq!(send(&mut d, &cmd("PINIT", "0"), ms(0)), ascii("ERROR07"));
    assert_eq!(send(&mut d, &cmd("PINIT", "zz"), ms(0)), ascii("ERROR07"));
    assert_eq!(send(&mut d, &cmd("PINIT", "+a"), ms(0)), ascii("ERROR07"));
    // Not initialised / not enabled.
    assert_eq!(send(&mut d, &cmd("PENA", "0aD"), ms(0)), ascii("ERROR0E"));
    assert_eq!(send(&mut d, &cmd("PDIS", "0a"), ms(0)), ascii("ERROR0E"));
    assert_eq!(send(&mut d, &cmd("PINIT", "0a"), ms(0)), ascii("OKAY"));
    assert_eq!(send(&mut d, &cmd("PDIS", "0a"), ms(0)), ascii("ERROR0F"));
    assert_eq!(send(&mut d, &cmd("PENA", "0aX"), ms(0)), ascii("ERROR09"));
    assert_eq!(send(&mut d, &cmd("PENA", "0as"), ms(0)), ascii("OKAY"));
    assert_eq!(send(&mut d, &cmd("PHSR", "05"), ms(0)), ascii("ERROR23"));
    // Polaris-only command on an Aurora.
    assert_eq!(
        send(&mut d, &cmd("PHRQ", "*********1****"), ms(0)),
        ascii("ERROR01")
    );
    // Tracking mode.
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(0)), ascii("OKAY"));
    assert_eq!(send(&mut d, &cmd("PINIT", "0a"), ms(0)), ascii("ERROR0C"));
    assert_eq!(send(&mut d, b"INIT:E3A5\r", ms(0)), ascii("ERROR0C"));
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(0)), ascii("ERROR0C"));
    assert_eq!(send(&mut d, &cmd("BX", "0002"), ms(0)), ascii("ERROR23"));
    assert_eq!(send(&mut d, &cmd("BX", "01"), ms(0)), ascii("ERROR07"));
    // Overlong input.
    let long = vec![b'A'; 2000];
    assert_eq!(send(&mut d, &long, ms(0)), ascii("ERROR02"));
    assert_eq!(send(&mut d, b"\r", ms(0)), Vec::<u8>::new());
}

/// Frame numbers of the first handle of a BX at each instant.
fn bx_frame<S: ToolSource>(d: &mut VirtualDevice<S>, now: Duration) -> u32 {
    let out = d.on_command_bytes(b"BX:080100EC\r", now);
    let (handles, _) = parse_bx(&out.reply);
    handles[0].3.unwrap().1
}

#[test]
fn frames_advance_at_40_hz_of_the_callers_clock() {
    let mut d = aurora();
    d.on_power_up(ms(0));
    setup_and_enable(&mut d, ms(0));
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(1000)), ascii("OKAY"));
    // The counter runs from power-up: 40 frames per second.
    assert_eq!(bx_frame(&mut d, ms(1000)), 40);
    assert_eq!(bx_frame(&mut d, ms(1024)), 40);
    assert_eq!(bx_frame(&mut d, ms(1025)), 41);
    assert_eq!(bx_frame(&mut d, ms(2000)), 80);
    assert_eq!(bx_frame(&mut d, ms(11_000)), 440);
    // The instants given to the source are the frames' own instants (k · 25 ms).
    let (_, frame, t) = *d.source().calls.last().unwrap();
    assert_eq!(frame, 440);
    assert_eq!(t, ms(11_000));
    let out = d.on_command_bytes(b"BX:080100EC\r", ms(11_030));
    assert_eq!(out.sent[0].instant, ms(11_025));
    // TSTOP/TSTART keep counting; TSTART 80 resets the counter.
    assert_eq!(send(&mut d, b"TSTOP:2C14\r", ms(12_000)), ascii("OKAY"));
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(13_000)), ascii("OKAY"));
    assert_eq!(bx_frame(&mut d, ms(13_000)), 520);
    // A TSTART off the frame grid keeps the frames' phase (frame k at k · 25 ms after power-up).
    assert_eq!(send(&mut d, b"TSTOP:2C14\r", ms(13_010)), ascii("OKAY"));
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(13_020)), ascii("OKAY"));
    assert_eq!(bx_frame(&mut d, ms(13_024)), 520);
    assert_eq!(bx_frame(&mut d, ms(13_025)), 521);
    assert_eq!(send(&mut d, b"TSTOP:2C14\r", ms(14_000)), ascii("OKAY"));
    assert_eq!(
        send(&mut d, &cmd("TSTART", "80"), ms(15_000)),
        ascii("OKAY")
    );
    assert_eq!(bx_frame(&mut d, ms(15_000)), 0);
    assert_eq!(bx_frame(&mut d, ms(15_100)), 4);
    let (_, frame, t) = *d.source().calls.last().unwrap();
    assert_eq!((frame, t), (4, ms(15_100)));
    // TSTART 40: faster mode, 15 ms frames.
    assert_eq!(send(&mut d, b"TSTOP:2C14\r", ms(16_000)), ascii("OKAY"));
    assert_eq!(
        send(&mut d, &cmd("TSTART", "c0"), ms(17_000)),
        ascii("OKAY")
    );
    assert_eq!(bx_frame(&mut d, ms(17_000)), 0);
    assert_eq!(bx_frame(&mut d, ms(17_150)), 10);
}

#[test]
fn polaris_like_runs_at_60_hz_with_handles_from_01() {
    let config = DeviceConfig::polaris()
        .with_port(PortConfig::new(1, six(7)))
        .with_port(PortConfig::new(2, Tool::Passive(ToolIdentity::passive(8))));
    let mut d = VirtualDevice::new(config, Recorder::default()).unwrap();
    assert_eq!(send(&mut d, b"INIT:E3A5\r", ms(0)), ascii("OKAY"));
    // The passive tool needs PHRQ, PVWR and PINIT.
    assert_eq!(
        send(&mut d, &cmd("PHRQ", "*********1****"), ms(0)),
        ascii("01")
    );
    assert_eq!(send(&mut d, &cmd("PINIT", "01"), ms(0)), ascii("ERROR13"));
    let rom = "0".repeat(128);
    for addr in ["0000", "0040"] {
        let p = format!("01{addr}{rom}");
        assert_eq!(send(&mut d, &cmd("PVWR", &p), ms(0)), ascii("OKAY"));
    }
    assert_eq!(
        send(&mut d, &cmd("PVWR", "01000000"), ms(0)),
        ascii("ERROR07")
    );
    assert_eq!(
        send(&mut d, &cmd("PHRQ", "*********1****"), ms(0)),
        ascii("ERROR2D")
    );
    assert_eq!(send(&mut d, &cmd("PINIT", "01"), ms(0)), ascii("OKAY"));
    // The wired tool appears on PHSR with the next handle.
    assert_eq!(send(&mut d, &cmd("PHSR", "02"), ms(0)), ascii("0102001"));
    assert_eq!(send(&mut d, &cmd("PINIT", "02"), ms(0)), ascii("OKAY"));
    assert_eq!(send(&mut d, &cmd("PENA", "01D"), ms(0)), ascii("OKAY"));
    assert_eq!(send(&mut d, &cmd("PENA", "02S"), ms(0)), ascii("OKAY"));
    let ver = send(&mut d, &cmd("VER", "0"), ms(0));
    assert!(
        String::from_utf8(ver)
            .unwrap()
            .starts_with("Polaris Spectra Control Firmware\n")
    );
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(0)), ascii("OKAY"));
    assert_eq!(bx_frame(&mut d, ms(1000)), 60);
    assert_eq!(bx_frame(&mut d, ms(1017)), 61);
    let out = d.on_command_bytes(b"BX:080100EC\r", ms(1017));
    let (h, _) = parse_bx(&out.reply);
    assert_eq!(h.iter().map(|x| x.0).collect::<Vec<_>>(), vec![1, 2]);
}

#[test]
fn out_of_volume_needs_option_0800() {
    let config = DeviceConfig::aurora()
        .with_port(PortConfig::new(1, six(1)))
        .with_port(PortConfig::new(3, Tool::FiveDof(ToolIdentity::five_dof(2))));
    let mut d = VirtualDevice::new(config, Recorder::default()).unwrap();
    setup_and_enable(&mut d, ms(0));
    send(&mut d, b"TSTART:5423\r", ms(0));
    d.source_mut().out_of_volume = true;
    d.source_mut().partial = true;
    let out = d.on_command_bytes(&cmd("BX", "0001"), ms(100));
    let (h, _) = parse_bx(&out.reply);
    assert_eq!(h[0].1, 0x02);
    assert_eq!(h[0].3.unwrap().0, 0x31 | 0x40 | 0x80);
    // 5DOF sensors never report "partially out of volume".
    assert_eq!(h[1].3.unwrap().0, 0x31 | 0x40);
    assert_eq!(out.sent[0].status, SentStatus::Missing);
    let out = d.on_command_bytes(&cmd("BX", "0801"), ms(100));
    let (h, _) = parse_bx(&out.reply);
    assert_eq!(h[0].1, 0x01);
    assert_eq!(h[0].3.unwrap().0, 0xF1);
    assert!(matches!(out.sent[0].status, SentStatus::Valid { .. }));
    // Same via TX, with the bits in the port status text.
    let tx = String::from_utf8(send(&mut d, &cmd("TX", "0001"), ms(100))).unwrap();
    assert!(tx.starts_with("020AMISSING000000F1"), "{tx}");
    let tx = String::from_utf8(send(&mut d, &cmd("TX", "0800"), ms(100))).unwrap();
    assert!(tx.starts_with("020A+07071"), "{tx}");
    // Missing readings.
    d.source_mut().missing = true;
    let out = d.on_command_bytes(&cmd("BX", "0801"), ms(200));
    let (h, _) = parse_bx(&out.reply);
    assert_eq!((h[0].1, h[0].3.unwrap().0), (0x02, 0x31));
}

#[test]
fn unplugged_tool_is_disabled_then_freed_and_replugged_with_a_new_handle() {
    let config = DeviceConfig::aurora().with_port(
        PortConfig::new(1, six(1))
            .with_unplug_at(ms(2000))
            .with_plug_at(ms(5000)),
    );
    let mut d = VirtualDevice::new(config, Recorder::default()).unwrap();
    assert_eq!(setup_and_enable(&mut d, ms(0)), vec![0x0A]);
    send(&mut d, b"TSTART:5423\r", ms(1000));
    let (h, sys) = parse_bx(&d.on_command_bytes(b"BX:080100EC\r", ms(1500)).reply);
    assert_eq!((h[0].1, sys), (0x01, 0));
    let out = d.on_command_bytes(b"BX:080100EC\r", ms(2500));
    let (h, sys) = parse_bx(&out.reply);
    assert_eq!((h[0].0, h[0].1, sys), (0x0A, 0x04, 0x80));
    assert_eq!(out.sent[0].status, SentStatus::Disabled);
    let tx = String::from_utf8(send(&mut d, b"TX:0801C19B\r", ms(2600))).unwrap();
    assert!(tx.starts_with("010ADISABLED\n0000"), "{tx}");
    send(&mut d, b"TSTOP:2C14\r", ms(3000));
    assert_eq!(send(&mut d, &cmd("PHSR", "01"), ms(3000)), ascii("010A030"));
    assert_eq!(
        send(&mut d, &cmd("PHINF", "0a0001"), ms(3000)),
        ascii("UNOCCUPIED")
    );
    assert_eq!(
        send(&mut d, &cmd("PINIT", "0a"), ms(3000)),
        ascii("ERROR0D")
    );
    assert_eq!(send(&mut d, &cmd("PHF", "0a"), ms(3000)), ascii("OKAY"));
    assert_eq!(send(&mut d, &cmd("PHSR", "00"), ms(3000)), ascii("00"));
    // Replugged: a new handle at the next PHSR (0A is free again and is reused).
    assert_eq!(send(&mut d, &cmd("PHSR", "02"), ms(5000)), ascii("010A001"));
}

#[test]
fn unpaced_mode_advances_one_frame_per_reply() {
    let config = DeviceConfig::default()
        .with_pacing(Pacing::Unpaced)
        .with_initial_frame(100);
    let mut d = VirtualDevice::new(config, Recorder::default()).unwrap();
    setup_and_enable(&mut d, ms(0));
    send(&mut d, b"TSTART:5423\r", ms(0));
    let frames: Vec<u32> = (0..5).map(|_| bx_frame(&mut d, ms(0))).collect();
    assert_eq!(frames, vec![100, 101, 102, 103, 104]);
    let tx = String::from_utf8(send(&mut d, b"TX:0801C19B\r", ms(0))).unwrap();
    assert!(tx.contains(&format!("{:08X}\n", 105)), "{tx}");
    let instants: Vec<Duration> = d.source().calls.iter().map(|c| c.2).collect();
    assert_eq!(instants[1] - instants[0], ms(25));
    send(&mut d, b"TSTOP:2C14\r", ms(0));
    send(&mut d, b"TSTART:5423\r", ms(0));
    assert_eq!(bx_frame(&mut d, ms(0)), 106);
}

#[test]
fn phinf_options() {
    let mut d = aurora();
    setup_and_enable(&mut d, ms(0));
    let id = ToolIdentity::six_dof(0x3A1F_0001);
    let info = format!(
        "{:<8}{:<12}{:<3}{:08X}31",
        id.tool_type, id.manufacturer, id.revision, id.serial
    );
    assert_eq!(send(&mut d, &cmd("PHINF", "0A0001"), ms(0)), ascii(&info));
    assert_eq!(send(&mut d, &cmd("PHINF", "0a"), ms(0)), ascii(&info));
    let loc = format!("{:08X}000100", d.config().scu_serial);
    assert_eq!(
        send(&mut d, &cmd("PHINF", "0a0021"), ms(0)),
        ascii(&format!("{info}{loc}"))
    );
    assert_eq!(
        send(&mut d, &cmd("PHINF", "0a0004"), ms(0)),
        ascii(&format!("{:<20}", id.part_number))
    );
    // The dual port's second channel.
    let loc = format!("{:08X}000201", d.config().scu_serial);
    assert_eq!(send(&mut d, &cmd("PHINF", "0c0020"), ms(0)), ascii(&loc));
    assert_eq!(
        send(&mut d, &cmd("PHINF", "0c0040"), ms(0)),
        ascii("ERROR23")
    );
}

#[test]
fn bytes_in_any_chunks_and_both_forms() {
    let mut d = aurora();
    let mut reply = Vec::new();
    for b in b"init \rINIT:E3A5\rphsr 02\r" {
        reply.extend(send(&mut d, &[*b], ms(0)));
    }
    let mut want = ascii("OKAY");
    want.extend(ascii("OKAY"));
    want.extend(ascii("020A0010B001"));
    assert_eq!(reply, want);
    assert_eq!(
        send(&mut d, b"pinit 0a\rpena 0ad\r", ms(0)),
        [ascii("OKAY"), ascii("OKAY")].concat()
    );
}

#[test]
fn resets() {
    let mut d = aurora();
    let out = d.on_power_up(ms(0));
    assert_eq!(out.reply, b"RESETBE6F\r");
    setup_and_enable(&mut d, ms(0));
    send(&mut d, b"COMM:500000048\r", ms(0));
    // RESET 0: soft, OKAY at 9600, no beep.
    let out = d.on_command_bytes(&cmd("RESET", "0"), ms(10));
    assert_eq!(out.reply, ascii("OKAY"));
    assert_eq!(
        out.effects,
        vec![
            Effect::CommChange {
                settings: CommSettings::default(),
                after_reply: false
            },
            Effect::Reset { hard: false }
        ]
    );
    assert!(!d.is_initialized());
    assert!(d.handles().is_empty());
    // RESET 1 and bare RESET: like a break.
    for c in [cmd("RESET", "1"), b"RESET \r".to_vec()] {
        let out = d.on_command_bytes(&c, ms(20));
        assert_eq!(out.reply, b"RESETBE6F\r");
        assert!(out.effects.contains(&Effect::Beep { count: 2 }));
    }
    // A break in tracking mode drops everything.
    setup_and_enable(&mut d, ms(30));
    send(&mut d, b"TSTART:5423\r", ms(30));
    assert_eq!(d.on_break(ms(40)).reply, b"RESETBE6F\r");
    assert!(!d.is_tracking());
    assert_eq!(send(&mut d, b"BX:080100EC\r", ms(50)), ascii("ERROR10"));
}

#[test]
fn no_enabled_handle_gives_an_empty_valid_reply() {
    let mut d = aurora();
    send(&mut d, b"INIT:E3A5\r", ms(0));
    send(&mut d, b"TSTART:5423\r", ms(0));
    let (h, sys) = parse_bx(&send(&mut d, b"BX:080100EC\r", ms(10)));
    assert!(h.is_empty());
    assert_eq!(sys, 0);
    assert_eq!(send(&mut d, b"TX:0801C19B\r", ms(10)), ascii("000000"));
}

#[test]
fn sent_frames_are_what_the_client_decodes() {
    let mut d = aurora();
    setup_and_enable(&mut d, ms(0));
    send(&mut d, b"TSTART:5423\r", ms(0));
    let out = d.on_command_bytes(b"BX:080100EC\r", ms(1000));
    let (h, _) = parse_bx(&out.reply);
    for (s, (handle, _, pose, tail)) in out.sent.iter().zip(&h) {
        assert_eq!(s.handle, *handle);
        assert_eq!(s.format, ReplyFormat::Bx);
        let p = pose.unwrap();
        match s.status {
            SentStatus::Valid { q, t, rms } => {
                assert_eq!(q, [p[0], p[1], p[2], p[3]].map(f64::from));
                assert_eq!(t, [p[4], p[5], p[6]].map(f64::from));
                assert_eq!(rms, f64::from(p[7]));
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(s.port_status, Some(tail.unwrap().0));
        assert_eq!(s.frame, tail.unwrap().1);
    }
    let out = d.on_command_bytes(b"TX:0801C19B\r", ms(1000));
    match out.sent[0].status {
        SentStatus::Valid { q, t, rms } => {
            let w = 7071.0 / 1e4;
            assert_eq!(q, [w, 0.0, w, 0.0]);
            // frame 40: x = 40 · 0.123456 + 1 = 5.93824 -> 5.94; y = -12.35; z = -250.00.
            assert_eq!(t, [5.94, -12.35, -250.0]);
            assert_eq!(rms, 0.1235);
        }
        other => panic!("{other:?}"),
    }
    let text = String::from_utf8(out.reply).unwrap();
    assert!(
        text.starts_with("030A+07071+00000+07071+00000+000594-001235-025000+01235"),
        "{text}"
    );
}

/// Decodes `bytes` with the crate's decoder for `what` and checks that re-encoding gives the same
/// bytes.
fn round_trip(what: &str, bytes: &[u8]) {
    use crate::codec::Reply;
    use crate::codec::{apirev::ApiRev, beep::Beep, bx::BxReply, okay, phinf::PhinfReply};
    use crate::codec::{phsr::Phsr, tx::TxReply, ver::Ver};
    let again = match what.split_once(':') {
        Some(("PHINF", opt)) => {
            let opt = u16::from_str_radix(opt, 16).unwrap();
            PhinfReply::decode(bytes, opt).unwrap().to_bytes().unwrap()
        }
        _ => match what {
            "OKAY" => okay::Okay::decode(bytes).unwrap().to_bytes().unwrap(),
            "ERROR" => okay::ErrorReply::decode(bytes).unwrap().to_bytes().unwrap(),
            "TEXT" => Ver::decode(bytes).unwrap().to_bytes().unwrap(),
            "APIREV" => ApiRev::decode(bytes).unwrap().to_bytes().unwrap(),
            "BEEP" => Beep::decode(bytes).unwrap().to_bytes().unwrap(),
            "PHSR" => Phsr::decode(bytes).unwrap().to_bytes().unwrap(),
            "BX" => BxReply::decode(bytes).unwrap().to_bytes().unwrap(),
            "TX" => TxReply::decode(bytes).unwrap().to_bytes().unwrap(),
            other => panic!("{other}"),
        },
    };
    assert_eq!(again, bytes, "{what}: {:?}", String::from_utf8_lossy(bytes));
}

#[test]
fn every_reply_decodes_and_re_encodes_with_the_codecs() {
    let config = DeviceConfig::aurora()
        .with_port(PortConfig::new(1, six(1)).with_unplug_at(ms(5000)))
        .with_port(PortConfig::new(2, dual()))
        .with_port(PortConfig::new(3, Tool::FiveDof(ToolIdentity::five_dof(3))));
    let mut d = VirtualDevice::new(config, Recorder::default()).unwrap();
    let check = |d: &mut VirtualDevice<Recorder>, what: &str, c: Vec<u8>, now: Duration| {
        let out = d.on_command_bytes(&c, now);
        round_trip(what, &out.reply);
        out
    };
    round_trip("TEXT", &d.on_power_up(ms(0)).reply);
    check(&mut d, "ERROR", cmd("PHSR", "00"), ms(0));
    check(&mut d, "OKAY", cmd("INIT", ""), ms(0));
    check(&mut d, "APIREV", cmd("APIREV", ""), ms(0));
    check(&mut d, "BEEP", cmd("BEEP", "2"), ms(0));
    check(&mut d, "TEXT", cmd("ECHO", "abc DEF"), ms(0));
    for v in ["0", "4", "5"] {
        check(&mut d, "TEXT", cmd("VER", v), ms(0));
    }
    check(&mut d, "PHSR", cmd("PHSR", "00"), ms(0));
    setup_and_enable(&mut d, ms(0));
    for opt in ["0001", "0004", "0020", "0021", "0025"] {
        for h in ["0a", "0b", "0c", "0d"] {
            check(
                &mut d,
                &format!("PHINF:{opt}"),
                cmd("PHINF", &format!("{h}{opt}")),
                ms(0),
            );
        }
    }
    for opt in ["00", "01", "02", "03", "04"] {
        check(&mut d, "PHSR", cmd("PHSR", opt), ms(0));
    }
    check(&mut d, "OKAY", cmd("TSTART", ""), ms(0));
    for (i, now) in [100u64, 2000, 5100, 6000].into_iter().enumerate() {
        d.source_mut().out_of_volume = i == 1;
        d.source_mut().missing = i == 3;
        for opt in ["0001", "0801"] {
            let bx = check(&mut d, "BX", cmd("BX", opt), ms(now));
            let tx = check(&mut d, "TX", cmd("TX", opt), ms(now));
            assert_eq!(bx.sent.len(), 4);
            assert_eq!(tx.sent.len(), 4);
        }
    }
    // After the unplug the first handle is disabled in both formats.
    let out = d.on_command_bytes(&cmd("TX", "0801"), ms(6000));
    assert_eq!(out.sent[0].status, SentStatus::Disabled);
    assert_eq!(out.sent[0].system_status, 0);
    check(&mut d, "OKAY", cmd("TSTOP", ""), ms(7000));
    check(&mut d, "PHINF:0001", cmd("PHINF", "0a0001"), ms(7000));
}

mod properties {
    use super::*;
    use crate::{ReplyEvent, ReplyExpectation, ReplyFramer};
    use proptest::prelude::*;

    const NAMES: &[&str] = &[
        "INIT", "COMM", "VER", "APIREV", "BEEP", "ECHO", "RESET", "TSTOP", "TSTART", "PHSR",
        "PHINF", "PHF", "PINIT", "PENA", "PDIS", "BX", "TX", "PHRQ", "PVWR", "GETINFO", "XYZ",
        "bx", "phsr",
    ];

    /// One command line: a name, parameters from a protocol-ish alphabet, either form, and a CRC
    /// that is sometimes wrong.
    fn command() -> impl Strategy<Value = Vec<u8>> {
        (
            0..NAMES.len(),
            "[0-9a-fA-FSDBs* ]{0,8}",
            any::<bool>(),
            prop::option::weighted(0.1, any::<u16>()),
        )
            .prop_map(|(i, params, colon, bad_crc)| {
                let mut c = encode_command(NAMES[i], params.trim(), colon);
                if let (true, Some(x)) = (colon, bad_crc) {
                    let n = c.len();
                    c[n - 5..n - 1].copy_from_slice(format!("{x:04X}").as_bytes());
                }
                c
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Whatever a client sends, each command line gets exactly one well-formed reply with a
        /// correct CRC, and nothing panics.
        #[test]
        fn every_command_gets_one_framed_reply(
            script in prop::collection::vec((command(), 0u64..200), 1..60),
            pacing in prop_oneof![Just(Pacing::Clock), Just(Pacing::Unpaced)],
        ) {
            let config = DeviceConfig::aurora()
                .with_pacing(pacing)
                .with_port(PortConfig::new(1, six(1)).with_unplug_at(ms(3000)).with_plug_at(ms(6000)))
                .with_port(PortConfig::new(2, dual()));
            let mut d = VirtualDevice::new(config, Recorder::default()).unwrap();
            // Start from a tracking device half of the time so that BX/TX paths are reached.
            let mut now = ms(0);
            if script.len() % 2 == 0 {
                setup_and_enable(&mut d, now);
                send(&mut d, b"TSTART:5423\r", now);
            }
            for (line, dt) in script {
                now += ms(dt);
                let out = d.on_command_bytes(&line, now);
                let binary = line.len() >= 2 && line[..2].eq_ignore_ascii_case(b"BX");
                let mut f = ReplyFramer::new();
                f.expect(if binary { ReplyExpectation::Binary } else { ReplyExpectation::Ascii });
                f.push(&out.reply);
                match f.next_event() {
                    ReplyEvent::Complete { len, crc_ok, .. } => {
                        prop_assert_eq!(len, out.reply.len(), "{:?}", String::from_utf8_lossy(&line));
                        prop_assert!(crc_ok);
                    }
                    other => prop_assert!(false, "{:?} -> {:?}", String::from_utf8_lossy(&line), other),
                }
                for s in &out.sent {
                    prop_assert!(d.config().ports.iter().any(|p| p.port == s.sensor.port));
                }
            }
        }

        /// Arbitrary bytes never panic the device.
        #[test]
        fn arbitrary_bytes_do_not_panic(chunks in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..64), 0..20)) {
            let mut d = aurora();
            for (i, c) in chunks.iter().enumerate() {
                d.on_command_bytes(c, ms(i as u64 * 10));
            }
        }
    }
}

/// The handle list of a PHSR reply.
fn phsr_handles(reply: &[u8]) -> Vec<String> {
    let text = std::str::from_utf8(&reply[..reply.len() - 5]).unwrap();
    let n = usize::from_str_radix(&text[..2], 16).unwrap();
    (0..n)
        .map(|i| text[2 + 5 * i..4 + 5 * i].to_string())
        .collect()
}

/// PLUS's NDI tracker (`EnableToolPorts`, ndicapi's `ndiCommand` with the colon form): free, init
/// (looping for split ports), enable with PHINF 0001, read PHINF 0025 locations, track with
/// TX:0801, and re-run the whole setup when the system status says a tool was plugged in.
#[test]
fn plus_style_session_with_replug() {
    let config = DeviceConfig::aurora()
        .with_port(
            PortConfig::new(1, six(0x11))
                .with_unplug_at(ms(2000))
                .with_plug_at(ms(4000)),
        )
        .with_port(PortConfig::new(2, dual()));
    let mut d = VirtualDevice::new(config, Recorder::default()).unwrap();
    let enable_tool_ports = |d: &mut VirtualDevice<Recorder>, now: Duration| {
        for h in phsr_handles(&send(d, &cmd("PHSR", "01"), now)) {
            assert_eq!(send(d, &cmd("PHF", &h), now), ascii("OKAY"));
        }
        loop {
            let hs = phsr_handles(&send(d, &cmd("PHSR", "02"), now));
            if hs.is_empty() {
                break;
            }
            for h in hs {
                assert_eq!(send(d, &cmd("PINIT", &h), now), ascii("OKAY"));
            }
        }
        for h in phsr_handles(&send(d, &cmd("PHSR", "03"), now)) {
            let info = send(d, &cmd("PHINF", &format!("{h}0001")), now);
            assert_eq!(info.len(), 33 + 5);
            assert_eq!(send(d, &cmd("PENA", &format!("{h}D")), now), ascii("OKAY"));
        }
        let mut locations = Vec::new();
        for h in phsr_handles(&send(d, &cmd("PHSR", "00"), now)) {
            let r = send(d, &cmd("PHINF", &format!("{h}0025")), now);
            let text = std::str::from_utf8(&r).unwrap();
            assert_eq!(text.len(), 33 + 20 + 14 + 5);
            // Port status (2 hex at 31..33) says enabled; location port and channel at 63..67.
            assert_eq!(&text[31..33], "31");
            locations.push((h, text[63..65].to_string(), text[65..67].to_string()));
        }
        locations
    };
    assert_eq!(send(&mut d, b"INIT:E3A5\r", ms(0)), ascii("OKAY"));
    assert_eq!(send(&mut d, &cmd("COMM", "50000"), ms(0)), ascii("OKAY"));
    let loc = enable_tool_ports(&mut d, ms(100));
    let want = |a: &str| {
        vec![
            (a.to_string(), "01".to_string(), "00".to_string()),
            ("0B".into(), "02".into(), "00".into()),
            ("0C".into(), "02".into(), "01".into()),
        ]
    };
    assert_eq!(loc, want("0A"));
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(200)), ascii("OKAY"));
    let tx = |d: &mut VirtualDevice<Recorder>, now| d.on_command_bytes(b"TX:0801C19B\r", now);
    let out = tx(&mut d, ms(1000));
    assert!(
        out.sent
            .iter()
            .all(|s| matches!(s.status, SentStatus::Valid { .. }))
    );
    let out = tx(&mut d, ms(2500));
    assert_eq!(out.sent[0].status, SentStatus::Disabled);
    assert_eq!(out.sent[0].system_status, 0x80);
    assert_eq!(tx(&mut d, ms(2525)).sent[0].system_status, 0);
    // Plugged in again: bit 6 once, then PLUS stops, re-runs the setup and starts again.
    let out = tx(&mut d, ms(4100));
    assert_eq!(out.sent[0].system_status, 0x40);
    assert_eq!(send(&mut d, b"TSTOP:2C14\r", ms(4110)), ascii("OKAY"));
    // The replugged tool got a new handle at the first PHSR (while 0A still waited to be freed).
    let mut again = want("0D");
    again.rotate_left(1);
    assert_eq!(enable_tool_ports(&mut d, ms(4120)), again);
    assert_eq!(send(&mut d, b"TSTART:5423\r", ms(4130)), ascii("OKAY"));
    let out = tx(&mut d, ms(4200));
    assert_eq!(out.sent.len(), 3);
    assert!(
        out.sent
            .iter()
            .all(|s| matches!(s.status, SentStatus::Valid { .. }))
    );
    assert_eq!(send(&mut d, b"COMM:00000\r", ms(5000)), ascii("ERROR04"));
    assert_eq!(send(&mut d, &cmd("COMM", "00000"), ms(5000)), ascii("OKAY"));
}

/// A source that unplugs port 1 from frame 50 on and reports it plugged again from 3 s on.
#[derive(Debug, Default)]
struct Flaky;

impl ToolSource for Flaky {
    fn sample(&mut self, sensor: SensorId, frame: u32, t: Duration) -> Reading {
        if sensor.port == 1 && frame >= 50 && t < ms(3000) {
            Reading::Unplugged
        } else {
            StaticSource.sample(sensor, frame, t)
        }
    }

    fn plugged(&mut self, port: u8, t: Duration) -> bool {
        !(port == 1 && (ms(1250)..ms(3000)).contains(&t))
    }
}

#[test]
fn source_reported_unplug_disables_the_handle() {
    let config = DeviceConfig::aurora()
        .with_port(PortConfig::new(1, six(1)))
        .with_port(PortConfig::new(2, six(2)));
    let mut d = VirtualDevice::new(config, Flaky).unwrap();
    d.on_power_up(ms(0));
    assert_eq!(setup_and_enable(&mut d, ms(0)), vec![0x0A, 0x0B]);
    send(&mut d, b"TSTART:5423\r", ms(0));
    let (h, _) = parse_bx(&send(&mut d, b"BX:080100EC\r", ms(1225)));
    assert_eq!((h[0].1, h[1].1), (0x01, 0x01));
    let (h, sys) = parse_bx(&send(&mut d, b"BX:080100EC\r", ms(1250)));
    assert_eq!((h[0].1, h[1].1, sys), (0x04, 0x01, 0x80));
    // Stays disabled (no further sample is asked for it); PHSR 01 lists it to be freed.
    let (h, sys) = parse_bx(&send(&mut d, b"BX:080100EC\r", ms(2000)));
    assert_eq!((h[0].1, sys), (0x04, 0));
    send(&mut d, b"TSTOP:2C14\r", ms(2000));
    assert_eq!(send(&mut d, &cmd("PHSR", "01"), ms(2000)), ascii("010A030"));
    // The source says it is back: the next PHSR gives it a new handle.
    assert_eq!(send(&mut d, &cmd("PHSR", "02"), ms(3000)), ascii("010C001"));
}
