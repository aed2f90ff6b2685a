//! The OpenIGTLink flags of `emcal proxy` (docs/slicer.md) and the server they start.

use std::io::Write as _;
use std::net::{IpAddr, Ipv4Addr};

use emcal_igtl::HeaderVersion;
use emcal_proxy::igtl::IgtlConfig;

use crate::io::igtl::{IgtlOptions, IgtlServer, IgtlSummary, parse_version, summary_lines};

/// Messages queued per OpenIGTLink client before its oldest are dropped (about a second of four
/// tools with their raw twins at 40 Hz).
const CLIENT_QUEUE: usize = 256;

/// OpenIGTLink flags (`--igtl-*`).
#[derive(Debug, Clone, clap::Args)]
pub struct IgtlArgs {
    /// Serve the poses over OpenIGTLink on this TCP port (e.g. 18944), for 3D Slicer's
    /// OpenIGTLinkIF: TRANSFORM messages named Sensor<handle>ToTracker (docs/slicer.md).
    #[arg(long, value_name = "N")]
    pub igtl_port: Option<u16>,
    /// The address the OpenIGTLink server listens on (default 127.0.0.1, this computer only).
    #[arg(long, value_name = "ADDR", requires = "igtl_port")]
    pub igtl_bind: Option<IpAddr>,
    /// Also send the uncorrected poses, as Sensor<handle>RawToTracker.
    #[arg(long, requires = "igtl_port")]
    pub igtl_raw: bool,
    /// OpenIGTLink header version of the messages: 1 (what Slicer expects) or 2.
    #[arg(long, value_name = "1|2", value_parser = parse_version, requires = "igtl_port")]
    pub igtl_version: Option<HeaderVersion>,
    /// No serial client: the proxy polls the device itself (INIT, COMM, tools, TSTART, BX) and
    /// offers no pty link.
    #[arg(long, requires = "igtl_port", conflicts_with = "link")]
    pub igtl_poll: bool,
}

impl IgtlArgs {
    /// Starts the server when `--igtl-port` is given, and prints `igtl listening ADDR`.
    pub fn start(&self) -> anyhow::Result<Option<IgtlServer>> {
        let Some(port) = self.igtl_port else {
            return Ok(None);
        };
        let server = IgtlServer::start(IgtlOptions {
            bind: self.igtl_bind.unwrap_or(IpAddr::V4(Ipv4Addr::LOCALHOST)),
            port,
            config: IgtlConfig {
                version: self.igtl_version.unwrap_or(HeaderVersion::V1),
                raw: self.igtl_raw,
            },
            queue: CLIENT_QUEUE,
        })?;
        let mut out = std::io::stdout().lock();
        writeln!(out, "igtl listening {}", server.local_addr())?;
        out.flush()?;
        Ok(Some(server))
    }
}

/// Stops the server and prints its summary lines.
pub fn finish(server: Option<IgtlServer>) -> anyhow::Result<()> {
    let Some(server) = server else { return Ok(()) };
    let summary: IgtlSummary = server.finish();
    let mut out = std::io::stdout().lock();
    for line in summary_lines(&summary) {
        writeln!(out, "{line}")?;
    }
    out.flush()?;
    Ok(())
}
