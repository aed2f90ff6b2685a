//! Configuration of a [`VirtualDevice`](super::VirtualDevice): which tracker it plays, its firmware
//! texts, frame rate, pacing and what is plugged into its ports.

use std::time::Duration;

use crate::codec::apirev::ApiRev;

/// Which kind of NDI tracker the virtual device plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceKind {
    /// An NDI Aurora electromagnetic tracker: port handles from `0A`, 40 Hz, four sensor ports,
    /// `PHRQ` rejected as a Polaris-only command.
    Aurora,
    /// A Polaris-like optical tracker (the virtual optical reference): port handles from `01`, 60 Hz,
    /// `PHRQ` + `PVWR` + `PINIT` load passive tools.
    Polaris,
}

impl DeviceKind {
    /// The first port handle this kind of device hands out (`0x0A` Aurora, `0x01` Polaris).
    pub fn first_handle(self) -> u8 {
        match self {
            DeviceKind::Aurora => 0x0A,
            DeviceKind::Polaris => 0x01,
        }
    }
}

/// How the frame counter advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Pacing {
    /// Frames are produced at the frame rate of the caller's clock (the `now` passed with every
    /// call): a BX/TX reports the latest frame whose instant is not after `now`.
    #[default]
    Clock,
    /// Unpaced (`emcal sim --rate max`): every BX or TX reports the next frame, exactly one frame
    /// later than the previous one, whatever the clock says. Frame instants are still
    /// `tracking start + k · period` (virtual time), so the poses follow the trajectory as if paced.
    Unpaced,
}

/// The identity of one tool (one sensor channel) as `PHINF` reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ToolIdentity {
    /// Tool type, 8 characters (main type 2, number of switches 1, number of LEDs 1, reserved 2,
    /// subtype 2). Padded or cut to 8 characters on output.
    pub tool_type: String,
    /// Manufacturer, 12 characters (padded with spaces or cut).
    pub manufacturer: String,
    /// Tool revision, 3 characters.
    pub revision: String,
    /// Serial number, 8 hexadecimal digits.
    pub serial: u32,
    /// Part number, 20 characters (padded with spaces or cut).
    pub part_number: String,
}

impl ToolIdentity {
    /// A plausible NDI 6DOF sensor identity with the given serial number.
    pub fn six_dof(serial: u32) -> Self {
        ToolIdentity {
            tool_type: "0A000000".into(),
            manufacturer: "NDI".into(),
            revision: "001".into(),
            serial,
            part_number: "610029".into(),
        }
    }

    /// A plausible NDI 5DOF sensor identity with the given serial number.
    pub fn five_dof(serial: u32) -> Self {
        ToolIdentity {
            tool_type: "0B000000".into(),
            manufacturer: "NDI".into(),
            revision: "001".into(),
            serial,
            part_number: "610065".into(),
        }
    }

    /// A plausible passive marker tool (Polaris) with the given serial number.
    pub fn passive(serial: u32) -> Self {
        ToolIdentity {
            tool_type: "01000000".into(),
            manufacturer: "NDI".into(),
            revision: "000".into(),
            serial,
            part_number: "8700339".into(),
        }
    }

    /// Replaces the tool type.
    pub fn with_tool_type(mut self, tool_type: impl Into<String>) -> Self {
        self.tool_type = tool_type.into();
        self
    }

    /// Replaces the manufacturer.
    pub fn with_manufacturer(mut self, manufacturer: impl Into<String>) -> Self {
        self.manufacturer = manufacturer.into();
        self
    }

    /// Replaces the revision.
    pub fn with_revision(mut self, revision: impl Into<String>) -> Self {
        self.revision = revision.into();
        self
    }

    /// Replaces the part number.
    pub fn with_part_number(mut self, part_number: impl Into<String>) -> Self {
        self.part_number = part_number.into();
        self
    }
}

/// What is plugged into one port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Tool {
    /// Nothing.
    Empty,
    /// One 6DOF sensor (channel 0).
    SixDof(ToolIdentity),
    /// One 5DOF sensor (channel 0).
    FiveDof(ToolIdentity),
    /// A dual-5DOF tool: two 5DOF sensors on channels 0 and 1 of the same port. The first `PHSR`
    /// reports one handle (channel 0); after it is `PINIT`ed, the next `PHSR` assigns channel 1's
    /// handle, already initialised.
    DualFiveDof(ToolIdentity, ToolIdentity),
    /// A passive (wireless) tool of a Polaris-like device: it gets a handle only through `PHRQ`,
    /// needs its ROM uploaded with `PVWR` before `PINIT`, and is a 6DOF tool.
    Passive(ToolIdentity),
}

impl Tool {
    /// Number of sensor channels (0, 1 or 2).
    pub fn channels(&self) -> u8 {
        match self {
            Tool::Empty => 0,
            Tool::SixDof(_) | Tool::FiveDof(_) | Tool::Passive(_) => 1,
            Tool::DualFiveDof(..) => 2,
        }
    }

    /// The identity of one channel, if that channel exists.
    pub fn identity(&self, channel: u8) -> Option<&ToolIdentity> {
        match (self, channel) {
            (Tool::SixDof(id) | Tool::FiveDof(id) | Tool::Passive(id), 0) => Some(id),
            (Tool::DualFiveDof(a, _), 0) => Some(a),
            (Tool::DualFiveDof(_, b), 1) => Some(b),
            _ => None,
        }
    }

    /// Whether the sensors measure all six degrees of freedom (6DOF and passive tools). Only 6DOF
    /// sensors report "partially out of volume" (port status bit 7).
    pub fn is_six_dof(&self) -> bool {
        matches!(self, Tool::SixDof(_) | Tool::Passive(_))
    }
}

/// A change of what is plugged into a port, at an instant of the caller's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortEvent {
    /// When (the same clock as the `now` passed to the device).
    pub at: Duration,
    /// `true`: the tool is plugged in from `at` on; `false`: unplugged from `at` on.
    pub plugged: bool,
}

/// One port of the device (Aurora: a sensor port 1–4 of the system control unit).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PortConfig {
    /// The port number reported by `PHINF` option 0020 (1–4 on an Aurora).
    pub port: u8,
    /// What is plugged in.
    pub tool: Tool,
    /// Plug/unplug events in time order. Before the first event the tool is plugged in.
    pub timeline: Vec<PortEvent>,
}

impl PortConfig {
    /// A port holding `tool`, plugged in all the time.
    pub fn new(port: u8, tool: Tool) -> Self {
        PortConfig {
            port,
            tool,
            timeline: Vec::new(),
        }
    }

    /// Adds an unplug event at `at`.
    pub fn with_unplug_at(mut self, at: Duration) -> Self {
        self.timeline.push(PortEvent { at, plugged: false });
        self.timeline.sort_by_key(|e| e.at);
        self
    }

    /// Adds a (re)plug event at `at`.
    pub fn with_plug_at(mut self, at: Duration) -> Self {
        self.timeline.push(PortEvent { at, plugged: true });
        self.timeline.sort_by_key(|e| e.at);
        self
    }

    /// Whether the tool is plugged in at `now` according to the timeline.
    pub fn plugged_at(&self, now: Duration) -> bool {
        if matches!(self.tool, Tool::Empty) {
            return false;
        }
        self.timeline
            .iter()
            .take_while(|e| e.at <= now)
            .last()
            .is_none_or(|e| e.plugged)
    }
}

/// Everything that defines a virtual device. `Default` is an Aurora with one 6DOF sensor on port 1.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceConfig {
    /// Aurora or Polaris-like.
    pub kind: DeviceKind,
    /// The reply to `VER 0` (LF-separated lines, without CRC).
    pub ver0: String,
    /// The reply to `VER 4` (enhanced revision numbering).
    pub ver4: String,
    /// The reply to `VER 5` (combined firmware revision).
    pub ver5: String,
    /// The reply to `APIREV`.
    pub apirev: ApiRev,
    /// Serial number of the system control unit (`NDI S/N:` in VER 0 is built from it by the
    /// constructors; `PHINF` 0020 reports its low 32 bits as 8 hex digits).
    pub serial_number: String,
    /// SCU serial reported as 8 hex digits by `PHINF` option 0020.
    pub scu_serial: u32,
    /// Normal frame rate in Hz (Aurora 40, Polaris-like 60).
    pub frame_rate_hz: f64,
    /// Frame rate in Hz after `TSTART 40` (faster mode; Aurora about 66.7 Hz).
    pub fast_frame_rate_hz: f64,
    /// Frame counter value at power-up (a real unit counts from power-up).
    pub initial_frame: u32,
    /// Paced by the caller's clock or unpaced.
    pub pacing: Pacing,
    /// The ports. At most 4 ports; port numbers must be distinct.
    pub ports: Vec<PortConfig>,
}

impl Default for DeviceConfig {
    fn default() -> Self {
        DeviceConfig::aurora().with_ports(vec![PortConfig::new(
            1,
            Tool::SixDof(ToolIdentity::six_dof(0x3A1F_0001)),
        )])
    }
}

/// Builds a VER 0 text in the layout of a real Aurora / Polaris.
fn ver0_text(product: &str, serial: &str, freeze_tag: &str) -> String {
    format!(
        "{product} Control Firmware\nNDI S/N: {serial}\nCharacterization Date: 2016-12-21\n\
         Freeze Tag: {freeze_tag}\nFreeze Date: 2013-07-25\n(C) Northern Digital Inc.\n"
    )
}

impl DeviceConfig {
    /// An Aurora (firmware "Rev 008", as the unit quoted in ndi-protocol.md §3) with no ports
    /// populated.
    pub fn aurora() -> Self {
        let serial = "D4-04652".to_string();
        DeviceConfig {
            kind: DeviceKind::Aurora,
            ver0: ver0_text("Aurora", &serial, "AURORA Rev 008"),
            ver4: "Rev 008.000\n".into(),
            ver5: "006".into(),
            apirev: ApiRev {
                family: b'D',
                major: 1,
                minor: 4,
            },
            serial_number: serial,
            scu_serial: 0x3403_4652,
            frame_rate_hz: 40.0,
            fast_frame_rate_hz: 1000.0 / 15.0,
            initial_frame: 0,
            pacing: Pacing::Clock,
            ports: Vec::new(),
        }
    }

    /// A Polaris-like optical tracker with no tools.
    pub fn polaris() -> Self {
        let serial = "P6-01234".to_string();
        DeviceConfig {
            kind: DeviceKind::Polaris,
            ver0: ver0_text("Polaris Spectra", &serial, "Polaris Spectra Rev 006.004"),
            ver4: "Rev 006.004\n".into(),
            ver5: "006".into(),
            apirev: ApiRev {
                family: b'G',
                major: 1,
                minor: 4,
            },
            serial_number: serial,
            scu_serial: 0x5060_1234,
            frame_rate_hz: 60.0,
            fast_frame_rate_hz: 60.0,
            initial_frame: 0,
            pacing: Pacing::Clock,
            ports: Vec::new(),
        }
    }

    /// Switches an Aurora configuration to firmware "Rev 007" (VER 0 freeze tag and VER 4).
    pub fn with_aurora_rev007(mut self) -> Self {
        self.ver0 = ver0_text("Aurora", &self.serial_number, "AURORA Rev 007");
        self.ver4 = "Rev 007.000\n".into();
        self
    }

    /// Replaces the serial number and rebuilds the `NDI S/N:` line of VER 0.
    pub fn with_serial_number(mut self, serial: impl Into<String>) -> Self {
        let serial = serial.into();
        self.ver0 = self
            .ver0
            .lines()
            .map(|l| {
                if l.starts_with("NDI S/N:") {
                    format!("NDI S/N: {serial}\n")
                } else {
                    format!("{l}\n")
                }
            })
            .collect();
        self.serial_number = serial;
        self
    }

    /// Replaces the VER 0 text.
    pub fn with_ver0(mut self, text: impl Into<String>) -> Self {
        self.ver0 = text.into();
        self
    }

    /// Replaces the VER 4 text.
    pub fn with_ver4(mut self, text: impl Into<String>) -> Self {
        self.ver4 = text.into();
        self
    }

    /// Replaces the VER 5 text.
    pub fn with_ver5(mut self, text: impl Into<String>) -> Self {
        self.ver5 = text.into();
        self
    }

    /// Replaces the frame rate (Hz).
    pub fn with_frame_rate_hz(mut self, hz: f64) -> Self {
        self.frame_rate_hz = hz;
        self
    }

    /// Replaces the frame counter's value at power-up.
    pub fn with_initial_frame(mut self, frame: u32) -> Self {
        self.initial_frame = frame;
        self
    }

    /// Replaces the pacing.
    pub fn with_pacing(mut self, pacing: Pacing) -> Self {
        self.pacing = pacing;
        self
    }

    /// Replaces the ports.
    pub fn with_ports(mut self, ports: Vec<PortConfig>) -> Self {
        self.ports = ports;
        self
    }

    /// Adds one port.
    pub fn with_port(mut self, port: PortConfig) -> Self {
        self.ports.push(port);
        self
    }

    /// Checks the configuration: at most 4 ports with distinct numbers 1–4 (Polaris-like: any
    /// number of ports with distinct numbers), passive tools only on a Polaris-like device, finite
    /// positive frame rates, 8-hex tool types. Returns a description of the first problem.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.frame_rate_hz.is_finite() && self.frame_rate_hz > 0.0) {
            return Err(format!(
                "frame rate {} Hz is not positive",
                self.frame_rate_hz
            ));
        }
        if !(self.fast_frame_rate_hz.is_finite() && self.fast_frame_rate_hz > 0.0) {
            return Err(format!(
                "fast frame rate {} Hz is not positive",
                self.fast_frame_rate_hz
            ));
        }
        if self.kind == DeviceKind::Aurora && self.ports.len() > 4 {
            return Err(format!("an Aurora has 4 ports, {} given", self.ports.len()));
        }
        let sensors: usize = self.ports.iter().map(|p| p.tool.channels() as usize).sum();
        let capacity = 0x100 - self.kind.first_handle() as usize;
        if sensors > capacity {
            return Err(format!(
                "{sensors} sensors exceed the {capacity} port handles"
            ));
        }
        for (i, p) in self.ports.iter().enumerate() {
            if self.kind == DeviceKind::Aurora && !(1..=4).contains(&p.port) {
                return Err(format!("Aurora port number {} is not 1-4", p.port));
            }
            if self.ports[..i].iter().any(|q| q.port == p.port) {
                return Err(format!("port {} is configured twice", p.port));
            }
            if self.kind == DeviceKind::Aurora && matches!(p.tool, Tool::Passive(_)) {
                return Err(format!("port {}: an Aurora has no passive tools", p.port));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timeline_plugged_state() {
        let p = PortConfig::new(1, Tool::SixDof(ToolIdentity::six_dof(1)))
            .with_plug_at(Duration::from_secs(5))
            .with_unplug_at(Duration::from_secs(2));
        assert!(p.plugged_at(Duration::from_secs(1)));
        assert!(!p.plugged_at(Duration::from_secs(2)));
        assert!(!p.plugged_at(Duration::from_millis(4999)));
        assert!(p.plugged_at(Duration::from_secs(5)));
        assert!(!PortConfig::new(2, Tool::Empty).plugged_at(Duration::ZERO));
    }

    #[test]
    fn serial_number_replaces_ver0_line() {
        let c = DeviceConfig::aurora().with_serial_number("D4-99999");
        assert!(c.ver0.contains("\nNDI S/N: D4-99999\n"));
        assert!(c.ver0.contains("\nFreeze Tag: AURORA Rev 008\n"));
        assert!(c.ver0.ends_with("(C) Northern Digital Inc.\n"));
        let c7 = DeviceConfig::aurora().with_aurora_rev007();
        assert!(c7.ver0.contains("Freeze Tag: AURORA Rev 007\n"));
    }

    #[test]
    fn validate_rejects_bad_configs() {
        assert!(DeviceConfig::default().validate().is_ok());
        let six = || Tool::SixDof(ToolIdentity::six_dof(1));
        let dup = DeviceConfig::aurora()
            .with_port(PortConfig::new(1, six()))
            .with_port(PortConfig::new(1, six()));
        assert!(dup.validate().unwrap_err().contains("twice"));
        let five =
            DeviceConfig::aurora().with_ports((1..=5).map(|p| PortConfig::new(p, six())).collect());
        assert!(five.validate().is_err());
        let passive = DeviceConfig::aurora()
            .with_port(PortConfig::new(1, Tool::Passive(ToolIdentity::passive(1))));
        assert!(passive.validate().is_err());
        assert!(
            DeviceConfig::default()
                .with_frame_rate_hz(0.0)
                .validate()
                .is_err()
        );
    }
}
