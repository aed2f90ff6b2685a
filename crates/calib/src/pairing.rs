//! Which tools are paired: explicit handles, or the contract's auto-pairing rule
//! (`interfaces.md`, "emcal fit").

use std::collections::BTreeMap;

use emcal_math::calibration::Calibration;
use emcal_math::registration::SensorKind;

use crate::handle::{Handle, parse_handle};
use crate::logs::{FrameObs, LogData};
use crate::{Error, Result};

/// Which tools are paired.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pairing {
    /// EM sensor handle on `/aurora/frames`.
    pub em_tool: u8,
    /// What that sensor measures (a 5DOF sensor: position and axis, its roll not).
    pub em_kind: SensorKind,
    /// Reference body on the calibration object, on `/reference/frames`.
    pub ref_tool: u8,
    /// Reference body fixed to the field generator, if any.
    pub ref_base: Option<u8>,
}

impl Pairing {
    /// The pairing a calibration file stores (handles as two hex digits).
    pub fn from_record(p: &emcal_math::calibration::Pairing) -> Result<Pairing> {
        let handle = |field: &'static str, s: &str| -> Result<u8> {
            parse_handle(s).map_err(|message| Error::BadStoredHandle { field, message })
        };
        Ok(Pairing {
            em_tool: handle("em_tool", &p.em_tool)?,
            em_kind: SensorKind::SixDof,
            ref_tool: handle("ref_tool", &p.ref_tool)?,
            ref_base: p
                .ref_base
                .as_deref()
                .map(|s| handle("ref_base", s))
                .transpose()?,
        })
    }

    /// The pairing as a calibration file stores it (handles as two hex digits).
    pub fn to_record(&self) -> emcal_math::calibration::Pairing {
        emcal_math::calibration::Pairing {
            em_tool: Handle(self.em_tool).to_string(),
            ref_tool: Handle(self.ref_tool).to_string(),
            ref_base: self.ref_base.map(|h| Handle(h).to_string()),
        }
    }
}

/// The handles chosen explicitly (`--em-tool`, `--ref-tool`, `--ref-base`); `None`: auto-paired
/// (or, for evaluation, the calibration's).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PairingChoice {
    /// EM sensor handle.
    pub em_tool: Option<u8>,
    /// Its kind (`--em-tool 0A:5dof`); `None`: 6DOF for a fit, the calibration's for an
    /// evaluation.
    pub em_kind: Option<SensorKind>,
    /// Reference body on the calibration object.
    pub ref_tool: Option<u8>,
    /// Reference body fixed to the field generator.
    pub ref_base: Option<u8>,
    /// Further EM sensors on the same calibration body (`--em-tool` repeated), each with its kind
    /// (`None`: 6DOF). A fit registers each and fits one field from all of them.
    pub more_em_tools: Vec<(u8, Option<SensorKind>)>,
}

/// Parses `--em-tool`: a handle (`0A`), optionally with the sensor's kind (`0A:5dof`, `0A:6dof`).
pub fn parse_em_tool(s: &str) -> std::result::Result<(u8, Option<SensorKind>), String> {
    match s.split_once(':') {
        None => Ok((parse_handle(s)?, None)),
        Some((h, kind)) => Ok((parse_handle(h)?, Some(kind.parse()?))),
    }
}

/// Chooses the handle of one topic by the contract's rule: the messages that have exactly one tool
/// `ok` must be at least half of all messages, and must name the same tool in at least half of all
/// messages. Otherwise refuse, listing every handle with its `ok` count.
pub fn auto_handle<'a>(
    frames: impl Iterator<Item = FrameObs<'a>>,
    topic: &str,
    flag: &str,
) -> Result<u8> {
    let mut total = 0usize;
    let mut single: BTreeMap<u8, usize> = BTreeMap::new();
    let mut ok_counts: BTreeMap<u8, usize> = BTreeMap::new();
    for f in frames {
        total += 1;
        let mut oks = f.tools.iter().filter(|t| t.ok);
        let first = oks.next();
        let more = oks.next().is_some();
        for t in f.tools.iter().filter(|t| t.ok) {
            *ok_counts.entry(t.handle).or_default() += 1;
        }
        if let (Some(t), false) = (first, more) {
            *single.entry(t.handle).or_default() += 1;
        }
    }
    if total == 0 {
        return Err(Error::NothingToPair {
            topic: topic.to_string(),
        });
    }
    let qualified: Vec<u8> = single
        .iter()
        .filter(|&(_, &n)| 2 * n >= total)
        .map(|(&h, _)| h)
        .collect();
    // Two tools can only both qualify at exactly half each: ambiguous, refuse.
    if let [h] = qualified[..] {
        return Ok(h);
    }
    let listing = if ok_counts.is_empty() {
        "no tool is ever ok".to_string()
    } else {
        ok_counts
            .iter()
            .map(|(h, n)| format!("{} ok in {n}", Handle(*h)))
            .collect::<Vec<_>>()
            .join(", ")
    };
    Err(Error::AmbiguousPairing {
        topic: topic.to_string(),
        total,
        listing,
        flag: flag.to_string(),
    })
}

/// Resolves the pairing over all logs: explicit handles win; the others are auto-paired. Every
/// chosen tool must be `ok` somewhere in every log.
pub fn resolve_pairing(logs: &[&LogData], choice: &PairingChoice) -> Result<Pairing> {
    let em_tool = match choice.em_tool {
        Some(h) => h,
        None => auto_handle(
            logs.iter().flat_map(|l| l.em.iter()),
            "/aurora/frames",
            "--em-tool",
        )?,
    };
    let ref_tool = match choice.ref_tool {
        Some(h) => h,
        None if choice.ref_base.is_some() => return Err(Error::RefBaseNeedsRefTool),
        None => auto_handle(
            logs.iter().flat_map(|l| l.reference.iter()),
            "/reference/frames",
            "--ref-tool",
        )?,
    };
    if choice.ref_base == Some(ref_tool) {
        return Err(Error::SameReferenceHandle { handle: ref_tool });
    }
    let pairing = Pairing {
        em_tool,
        em_kind: choice.em_kind.unwrap_or_default(),
        ref_tool,
        ref_base: choice.ref_base,
    };
    for log in logs {
        for (flag, handle, frames) in [
            ("--em-tool", Some(em_tool), &log.em),
            ("--ref-tool", Some(ref_tool), &log.reference),
            ("--ref-base", pairing.ref_base, &log.reference),
        ] {
            if let Some(h) = handle
                && !frames.ever_ok(h)
            {
                return Err(Error::ToolNeverOk {
                    path: log.path.clone(),
                    handle: h,
                    flag: flag.to_string(),
                });
            }
        }
    }
    Ok(pairing)
}

/// The pairings of the further EM sensors of `choice` ([`PairingChoice::more_em_tools`]): the
/// reference bodies of `primary`; each sensor must be ok somewhere in every log, and no handle
/// may be given twice.
pub fn more_sensors(
    logs: &[&LogData],
    primary: &Pairing,
    choice: &PairingChoice,
) -> Result<Vec<Pairing>> {
    let mut out: Vec<Pairing> = Vec::new();
    for &(handle, kind) in &choice.more_em_tools {
        if handle == primary.em_tool || out.iter().any(|p| p.em_tool == handle) {
            return Err(Error::SameEmHandle { handle });
        }
        for log in logs {
            if !log.em.ever_ok(handle) {
                return Err(Error::ToolNeverOk {
                    path: log.path.clone(),
                    handle,
                    flag: "--em-tool".to_string(),
                });
            }
        }
        out.push(Pairing {
            em_tool: handle,
            em_kind: kind.unwrap_or_default(),
            ..*primary
        });
    }
    Ok(out)
}

/// The pairing for evaluating a calibration: the explicit handles override the calibration's (an
/// explicit reference tool drops the stored base body unless a base is given too).
pub fn pairing_for(calibration: &Calibration, choice: &PairingChoice) -> Result<Pairing> {
    let stored = Pairing::from_record(&calibration.pairing)?;
    let em_tool = choice.em_tool.unwrap_or(stored.em_tool);
    Ok(Pairing {
        em_tool,
        em_kind: choice.em_kind.unwrap_or_else(|| {
            calibration
                .sensor_kind(&Handle(em_tool).to_string())
                .unwrap_or_default()
        }),
        ref_tool: choice.ref_tool.unwrap_or(stored.ref_tool),
        ref_base: choice.ref_base.or(if choice.ref_tool.is_some() {
            None
        } else {
            stored.ref_base
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logs::test_obs::{frames as topic, tool};

    #[test]
    fn auto_pairing_takes_the_single_ok_tool() {
        // 10 frames: tool 0A ok alone in 6, with 0B in 2, nothing in 2.
        let mut frames = Vec::new();
        for i in 0..6 {
            frames.push((i, vec![tool(10, true), tool(11, false)]));
        }
        for i in 6..8 {
            frames.push((i, vec![tool(10, true), tool(11, true)]));
        }
        for i in 8..10 {
            frames.push((i, vec![tool(10, false), tool(11, false)]));
        }
        let frames = topic(frames);
        assert_eq!(
            auto_handle(frames.iter(), "/aurora/frames", "--em-tool").unwrap(),
            10
        );
    }

    #[test]
    fn auto_pairing_refuses_two_bodies_and_lists_counts() {
        let frames = topic(
            (0..10)
                .map(|i| (i, vec![tool(1, true), tool(2, i < 7)]))
                .collect(),
        );
        let err = auto_handle(frames.iter(), "/reference/frames", "--ref-tool").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("01 ok in 10"), "{msg}");
        assert!(msg.contains("02 ok in 7"), "{msg}");
        assert!(msg.contains("--ref-tool"), "{msg}");
        // Exactly one ok per message, but split 5/5 over two tools: ambiguous, refused.
        let frames = topic(
            (0..10)
                .map(|i| (i, vec![tool(1, i % 2 == 0), tool(2, i % 2 == 1)]))
                .collect(),
        );
        assert!(auto_handle(frames.iter(), "t", "f").is_err());
        // 6/4: the tool alone in 6 of 10 is taken.
        let frames = topic(
            (0..10)
                .map(|i| (i, vec![tool(1, i < 6), tool(2, i >= 6)]))
                .collect(),
        );
        assert_eq!(auto_handle(frames.iter(), "t", "f").unwrap(), 1);
        // 4 of 10: refused.
        let frames = topic(
            (0..10)
                .map(|i| (i, vec![tool(1, i < 4), tool(2, i >= 6)]))
                .collect(),
        );
        assert!(auto_handle(frames.iter(), "t", "f").is_err());
        assert!(auto_handle(topic(Vec::new()).iter(), "t", "f").is_err());
    }

    #[test]
    fn em_tools_parse_with_an_optional_kind() {
        assert_eq!(parse_em_tool("0A"), Ok((10, None)));
        assert_eq!(
            parse_em_tool("0b:5dof"),
            Ok((11, Some(SensorKind::FiveDof)))
        );
        assert_eq!(parse_em_tool("0A:6DOF"), Ok((10, Some(SensorKind::SixDof))));
        for bad in ["0A:", "0A:4dof", "XY:5dof", ":5dof", "0A:5dof:x"] {
            assert!(parse_em_tool(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn pairing_checks_tools_exist() {
        let log = LogData {
            path: "a.mcap".into(),
            em: topic(vec![(1, vec![tool(10, true)])]),
            reference: topic(vec![(1, vec![tool(1, true)])]),
            ..Default::default()
        };
        let p = resolve_pairing(&[&log], &PairingChoice::default()).unwrap();
        assert_eq!(
            p,
            Pairing {
                em_tool: 10,
                em_kind: SensorKind::SixDof,
                ref_tool: 1,
                ref_base: None
            }
        );
        let choice = PairingChoice {
            em_tool: Some(11),
            ..Default::default()
        };
        let err = resolve_pairing(&[&log], &choice).unwrap_err().to_string();
        assert!(err.contains("tool 0B (--em-tool) is never ok"), "{err}");
        let choice = PairingChoice {
            ref_base: Some(1),
            ..Default::default()
        };
        assert!(resolve_pairing(&[&log], &choice).is_err());
    }
}
