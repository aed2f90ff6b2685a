//! The device's byte output: every reply goes through this module, which uses the crate's codecs.

use std::time::Duration;

use super::config::ToolIdentity;
use super::output::{Output, ReplyFormat, SentFrame, SentStatus};
use super::source::SensorId;
use crate::RESET_REPLY;
use crate::codec::Reply;
use crate::codec::apirev::ApiRev;
use crate::codec::beep::Beep;
use crate::codec::bx::{BxHandle, BxReply, HandleData};
use crate::codec::fixed_text;
use crate::codec::okay::{ErrorReply, Okay};
use crate::codec::phinf::{Location, Phinf, PhinfReply, ToolInfo};
use crate::codec::phsr::{Phsr, PhsrEntry};
use crate::codec::tx::{Q_SCALE, TxData, TxHandle, TxReply, quantize_pose};
use crate::codec::ver::Ver;

/// What one handle reports in one frame, before encoding: the TX codec's shape, but with the
/// source's full-precision values (not yet on the TX grid). `Unoccupied` is never produced.
pub(super) type Data = TxData;

/// One handle of a BX/TX reply.
#[derive(Debug, Clone, Copy)]
pub(super) struct HandleFrame {
    pub handle: u8,
    pub sensor: SensorId,
    pub data: Data,
}

/// Device error code for an internal failure (a reply that could not be encoded).
const INTERNAL_ERROR: u8 = 0x1A;

/// Appends the encoding of `reply`; should encoding fail (it cannot for the values the device
/// builds), the partial bytes are dropped and `ERROR1A` (internal error) is sent instead.
fn put<R: Reply>(reply: &R, out: &mut Vec<u8>) {
    let start = out.len();
    if reply.encode(out).is_err() {
        out.truncate(start);
        error(INTERNAL_ERROR, out);
    }
}

/// Free text followed by its CRC and CR (VER, ECHO, PHRQ's handle, RESET).
pub(super) fn text(text: &str, out: &mut Vec<u8>) {
    put(&Ver(text.to_owned()), out);
}

pub(super) fn okay(out: &mut Vec<u8>) {
    put(&Okay, out);
}

pub(super) fn error(code: u8, out: &mut Vec<u8>) {
    let start = out.len();
    if ErrorReply(code).encode(out).is_err() {
        out.truncate(start);
    }
}

pub(super) fn reset(out: &mut Vec<u8>) {
    out.extend_from_slice(RESET_REPLY);
}

pub(super) fn apirev(rev: &ApiRev, out: &mut Vec<u8>) {
    put(rev, out);
}

pub(super) fn beep(started: bool, out: &mut Vec<u8>) {
    put(&Beep(u8::from(started)), out);
}

fn put_phinf(reply: &PhinfReply, out: &mut Vec<u8>) {
    let start = out.len();
    if reply.encode(out).is_err() {
        out.truncate(start);
        error(INTERNAL_ERROR, out);
    }
}

pub(super) fn unoccupied(out: &mut Vec<u8>) {
    put_phinf(&PhinfReply::Unoccupied, out);
}

pub(super) fn phsr(entries: &[(u8, u16)], out: &mut Vec<u8>) {
    let entries = entries
        .iter()
        .map(|&(handle, status)| PhsrEntry { handle, status })
        .collect();
    put(&Phsr(entries), out);
}

fn two_digits(v: u8) -> [u8; 2] {
    [b'0' + (v / 10) % 10, b'0' + v % 10]
}

#[allow(clippy::too_many_arguments)]
pub(super) fn phinf(
    option: u16,
    identity: Option<&ToolIdentity>,
    port_status: u32,
    scu_serial: u32,
    port: u8,
    channel: u8,
    out: &mut Vec<u8>,
) {
    let fallback = ToolIdentity::six_dof(0);
    let id = identity.unwrap_or(&fallback);
    let mut scu = [0u8; 8];
    scu.copy_from_slice(format!("{scu_serial:08X}").as_bytes());
    let info = Phinf {
        tool_info: (option & 0x0001 != 0).then(|| ToolInfo {
            tool_type: fixed_text(&id.tool_type),
            manufacturer: fixed_text(&id.manufacturer),
            revision: fixed_text(&id.revision),
            serial: id.serial,
            port_status: (port_status & 0xFF) as u8,
        }),
        part_number: (option & 0x0004 != 0).then(|| fixed_text(&id.part_number)),
        location: (option & 0x0020 != 0).then_some(Location {
            scu_serial: scu,
            reserved: *b"00",
            port: two_digits(port),
            channel: two_digits(channel),
        }),
    };
    put_phinf(&PhinfReply::Info(info), out);
}

/// Encodes a BX or TX reply of `frames`, appends it to `out.reply` and records what was sent:
/// the reply is decoded again with the crate's decoders, so the recorded values are exactly what
/// a client reads (float32 for BX, the TX grid for TX).
pub(super) fn tracking(
    format: ReplyFormat,
    frames: &[HandleFrame],
    system_status: u16,
    instant: Duration,
    out: &mut Output,
) {
    let reply_frame = frames
        .iter()
        .find_map(|f| match f.data {
            Data::Valid { frame, .. } | Data::Missing { frame, .. } => Some(frame),
            Data::Disabled | Data::Unoccupied => None,
        })
        .unwrap_or(0);
    let start = out.reply.len();
    let decoded: Option<Vec<(SentStatus, Option<u32>, u32)>> = match format {
        ReplyFormat::Bx => {
            let reply = bx_reply(frames, system_status);
            put(&reply, &mut out.reply);
            BxReply::decode(&out.reply[start..]).ok().map(|r| {
                r.handles
                    .iter()
                    .map(|h| match h.data {
                        HandleData::Valid {
                            q,
                            t,
                            rms,
                            port_status,
                            frame,
                        } => (
                            SentStatus::Valid {
                                q: q.map(f64::from),
                                t: t.map(f64::from),
                                rms: f64::from(rms),
                            },
                            Some(port_status),
                            frame,
                        ),
                        HandleData::Missing { port_status, frame } => {
                            (SentStatus::Missing, Some(port_status), frame)
                        }
                        HandleData::Disabled => (SentStatus::Disabled, None, reply_frame),
                    })
                    .collect()
            })
        }
        ReplyFormat::Tx => {
            let reply = tx_reply(frames, system_status);
            put(&reply, &mut out.reply);
            TxReply::decode(&out.reply[start..]).ok().map(|r| {
                r.handles
                    .iter()
                    .map(|h| match h.data {
                        TxData::Valid {
                            q,
                            t,
                            err,
                            port_status,
                            frame,
                        } => (
                            SentStatus::Valid { q, t, rms: err },
                            Some(port_status),
                            frame,
                        ),
                        TxData::Missing { port_status, frame } => {
                            (SentStatus::Missing, Some(port_status), frame)
                        }
                        TxData::Disabled | TxData::Unoccupied => {
                            (SentStatus::Disabled, None, reply_frame)
                        }
                    })
                    .collect()
            })
        }
    };
    // A reply that does not decode (an internal error was sent instead) records nothing.
    let Some(decoded) = decoded else { return };
    for (f, (status, port_status, frame)) in frames.iter().zip(decoded) {
        out.sent.push(SentFrame {
            format,
            handle: f.handle,
            sensor: f.sensor,
            frame,
            instant,
            port_status,
            status,
            system_status,
        });
    }
}

/// Float32 values as a BX reply carries them (non-finite values are sent as 0, identity for q).
fn bx_reply(frames: &[HandleFrame], system_status: u16) -> BxReply {
    let finite = |v: f64| if v.is_finite() { v as f32 } else { 0.0 };
    let data = |d: Data| match d {
        Data::Valid {
            q,
            t,
            err,
            port_status,
            frame,
        } => HandleData::Valid {
            q: if q.iter().all(|v| v.is_finite()) {
                q
            } else {
                [1.0, 0.0, 0.0, 0.0]
            }
            .map(|v| v as f32),
            t: t.map(finite),
            rms: finite(err),
            port_status,
            frame,
        },
        Data::Missing { port_status, frame } => HandleData::Missing { port_status, frame },
        Data::Disabled | Data::Unoccupied => HandleData::Disabled,
    };
    let handles = frames
        .iter()
        .map(|f| BxHandle {
            handle: f.handle,
            data: data(f.data),
        })
        .collect();
    BxReply {
        handles,
        system_status,
    }
}

/// Values on the TX grid as a device rounds them ([`quantize_pose`]; indicator to 1e-4 in 0–9.9999).
fn tx_reply(frames: &[HandleFrame], system_status: u16) -> TxReply {
    let data = |d: Data| match d {
        Data::Valid {
            q,
            t,
            err,
            port_status,
            frame,
        } => {
            let (q, t) = quantize_pose(q, t);
            let err = if err.is_finite() { err } else { 0.0 };
            let err = (err.clamp(0.0, 9.9999) * Q_SCALE).round() / Q_SCALE;
            Data::Valid {
                q,
                t,
                err,
                port_status,
                frame,
            }
        }
        other => other,
    };
    let handles = frames
        .iter()
        .map(|f| TxHandle {
            handle: f.handle,
            data: data(f.data),
        })
        .collect();
    TxReply {
        handles,
        system_status,
    }
}
