//! Where the virtual device's poses come from: the [`ToolSource`] trait.

use std::time::Duration;

/// One sensor of the device: a port (its configured number) and a channel (0, or 1 for the second
/// half of a dual-5DOF tool).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SensorId {
    /// The port number as configured ([`PortConfig::port`](super::PortConfig::port)).
    pub port: u8,
    /// The channel, 0 or 1.
    pub channel: u8,
}

/// What a sensor measured in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// A pose. `q = [w, x, y, z]` (unit), `t` in mm, `rms` the indicator value (ignored and reported
    /// as 0 for 5DOF sensors).
    Valid {
        /// Orientation, scalar first.
        q: [f64; 4],
        /// Position in mm.
        t: [f64; 3],
        /// Indicator / RMS error value.
        rms: f64,
        /// Wholly out of the characterised volume (port status bit 6).
        out_of_volume: bool,
        /// Partially out of volume (port status bit 7; only 6DOF sensors report it).
        partially_out_of_volume: bool,
    },
    /// The sensor is plugged in but gave no pose in this frame (status "missing").
    Missing,
    /// The tool has been unplugged: the handle is reported as disabled and becomes a handle to be
    /// freed; a replugged tool gets a new handle at the next `PHSR`.
    Unplugged,
}

/// The source of the poses a virtual device reports (an emcal-sim scene, a test script, ...).
///
/// The device asks once per (sensor, frame) and caches the answer, so a BX and a TX of the same
/// frame report the same pose.
pub trait ToolSource {
    /// The reading of `sensor` in frame number `frame`, whose instant is `t` on the caller's clock
    /// (in unpaced mode, the virtual instant `tracking start + k · period`).
    fn sample(&mut self, sensor: SensorId, frame: u32, t: Duration) -> Reading;

    /// Whether the tool in `port` is plugged in at `t`, in addition to the configured timeline.
    /// `PHSR` consults it. The default says yes.
    fn plugged(&mut self, port: u8, t: Duration) -> bool {
        let _ = (port, t);
        true
    }
}

impl<S: ToolSource + ?Sized> ToolSource for &mut S {
    fn sample(&mut self, sensor: SensorId, frame: u32, t: Duration) -> Reading {
        (**self).sample(sensor, frame, t)
    }

    fn plugged(&mut self, port: u8, t: Duration) -> bool {
        (**self).plugged(port, t)
    }
}

impl<S: ToolSource + ?Sized> ToolSource for Box<S> {
    fn sample(&mut self, sensor: SensorId, frame: u32, t: Duration) -> Reading {
        (**self).sample(sensor, frame, t)
    }

    fn plugged(&mut self, port: u8, t: Duration) -> bool {
        (**self).plugged(port, t)
    }
}

/// A source that reports the same pose for every sensor (identity orientation at the origin of
/// the sensor's port: `t = [10·port, 5·channel, -200]` mm). Useful for tests and for a device
/// without a scene.
#[derive(Debug, Clone, Copy, Default)]
pub struct StaticSource;

impl ToolSource for StaticSource {
    fn sample(&mut self, sensor: SensorId, _frame: u32, _t: Duration) -> Reading {
        Reading::Valid {
            q: [1.0, 0.0, 0.0, 0.0],
            t: [
                10.0 * f64::from(sensor.port),
                5.0 * f64::from(sensor.channel),
                -200.0,
            ],
            rms: 0.05,
            out_of_volume: false,
            partially_out_of_volume: false,
        }
    }
}
