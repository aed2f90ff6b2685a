//! The OpenIGTLink server of `emcal proxy --igtl-port`: a TCP listener and its clients on a
//! thread of their own.
//!
//! The proxy's loop hands each BX/TX reply's records to [`IgtlServer::frame`]: a copy into a
//! bounded channel (a full channel drops the frame, counted) and, only when the server thread is
//! asleep, one byte to wake it. Everything else happens on the server thread, so a slow client
//! never delays the serial path:
//!
//! - `poll` on the wake socket, the listener and every client (writable interest only while the
//!   client has something queued);
//! - each frame is encoded once ([`IgtlEncoder`]) and its messages copied into every client's
//!   bounded queue; a full queue drops its oldest whole message (never one partly written) and
//!   counts it;
//! - writes are non-blocking; what the socket does not take stays queued;
//! - what a client sends is decoded: `GET_CAPABIL` is answered with `CAPABILITY` (TRANSFORM,
//!   STATUS), `GET_STATUS` with `STATUS` OK, other messages are ignored; a malformed message (bad
//!   header, body over [`MAX_CLIENT_BODY`], bad CRC, a content of a known type that does not
//!   decode) closes that connection with one log line.

use std::collections::VecDeque;
use std::io::{ErrorKind, Read as _, Write as _};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::os::fd::AsFd;
use std::os::unix::net::UnixStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context as _;
use crossbeam_channel::{Receiver, Sender, TrySendError};
use emcal_igtl::{
    Body, Capability, Decoder, DecoderOptions, HeaderVersion, Status, StatusCode, TypeName,
};
use emcal_log::FrameRecord;
use emcal_proxy::LatencyHistogram;
use emcal_proxy::igtl::{FrameMessages, IgtlConfig, IgtlEncoder, Slot};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};

/// Largest message body a client may send (larger closes the connection).
pub const MAX_CLIENT_BODY: u64 = 1 << 20;
/// Frames waiting for the server thread (more are dropped and counted).
const FEED_CAPACITY: usize = 256;
/// The kernel send buffer asked for per client (Linux doubles it).
const CLIENT_SNDBUF: usize = 16 << 10;
/// How long the server thread sleeps at most (bounds the reaction to a stop).
const POLL_MS: u16 = 100;

/// Options of the server.
#[derive(Debug, Clone)]
pub struct IgtlOptions {
    /// Address to bind (127.0.0.1 unless the user says otherwise).
    pub bind: IpAddr,
    /// TCP port (0: any free port).
    pub port: u16,
    /// What is sent.
    pub config: IgtlConfig,
    /// Messages queued per client before the oldest are dropped.
    pub queue: usize,
}

/// One client's account, for the summary.
#[derive(Debug, Clone)]
pub struct ClientSummary {
    /// The client's address.
    pub peer: SocketAddr,
    /// Messages written whole.
    pub sent: u64,
    /// Messages dropped from its full queue.
    pub dropped: u64,
    /// Median time from a frame's `log_time` to its transform written to the socket.
    pub delay_p50: Option<Duration>,
    /// The 99th percentile of the same.
    pub delay_p99: Option<Duration>,
    /// Why it ended (`None`: still connected at the end).
    pub closed: Option<String>,
}

/// What the server did.
#[derive(Debug, Clone, Default)]
pub struct IgtlSummary {
    /// Clients accepted.
    pub clients: u64,
    /// Messages written whole, over all clients.
    pub sent: u64,
    /// Frames the proxy handed over that the server thread could not take in time.
    pub feed_dropped: u64,
    /// Frames encoded.
    pub frames: u64,
    /// Every client, in the order they came.
    pub per_client: Vec<ClientSummary>,
}

/// A frame as the log gets it.
struct Item {
    raw: FrameRecord,
    corrected: Option<FrameRecord>,
}

/// The handle the proxy holds: feeds frames, stops the thread.
#[derive(Debug)]
pub struct IgtlServer {
    feed: Sender<Item>,
    wake: UnixStream,
    shared: Arc<Shared>,
    local: SocketAddr,
    thread: Option<JoinHandle<IgtlSummary>>,
}

#[derive(Debug, Default)]
struct Shared {
    asleep: AtomicBool,
    stop: AtomicBool,
    feed_dropped: AtomicU64,
}

impl std::fmt::Debug for Item {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Item")
            .field("log_time", &self.raw.log_time)
            .finish()
    }
}

impl IgtlServer {
    /// Binds the listener (an error names the address) and starts the server thread.
    pub fn start(options: IgtlOptions) -> anyhow::Result<IgtlServer> {
        let addr = SocketAddr::new(options.bind, options.port);
        let listener = TcpListener::bind(addr)
            .with_context(|| format!("cannot listen for OpenIGTLink clients on {addr}"))?;
        listener.set_nonblocking(true)?;
        let local = listener.local_addr()?;
        let (wake, wake_rx) = UnixStream::pair().context("igtl wake socket")?;
        wake.set_nonblocking(true)?;
        wake_rx.set_nonblocking(true)?;
        let (feed, rx) = crossbeam_channel::bounded(FEED_CAPACITY);
        let shared = Arc::new(Shared::default());
        let mut thread = ServerThread {
            listener,
            wake: wake_rx,
            rx,
            shared: Arc::clone(&shared),
            encoder: IgtlEncoder::new(options.config),
            messages: FrameMessages::default(),
            clients: Vec::new(),
            queue: options.queue.max(1),
            summary: IgtlSummary::default(),
            read_buf: vec![0; 16 << 10],
        };
        let handle = std::thread::Builder::new()
            .name("igtl".into())
            .spawn(move || thread.run())
            .context("cannot start the OpenIGTLink thread")?;
        tracing::info!("OpenIGTLink server on {local}");
        Ok(IgtlServer {
            feed,
            wake,
            shared,
            local,
            thread: Some(handle),
        })
    }

    /// The address clients connect to.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Hands one reply's records over (never blocks; a full channel drops the frame, counted).
    pub fn frame(&self, raw: &FrameRecord, corrected: Option<&FrameRecord>) {
        let item = Item {
            raw: *raw,
            corrected: corrected.copied(),
        };
        match self.feed.try_send(item) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.shared.feed_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.wake();
    }

    fn wake(&self) {
        if self.shared.asleep.swap(false, Ordering::SeqCst) {
            // A full socket means a wake-up is already pending.
            let _ = (&self.wake).write(&[1]);
        }
    }

    /// Stops the thread (clients are closed) and returns what it did.
    pub fn finish(mut self) -> IgtlSummary {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.asleep.store(true, Ordering::SeqCst);
        self.wake();
        let mut summary = self
            .thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default();
        summary.feed_dropped = self.shared.feed_dropped.load(Ordering::Relaxed);
        summary
    }
}

/// One connected client.
struct Client {
    stream: TcpStream,
    peer: SocketAddr,
    out: OutQueue,
    decoder: Decoder,
}

/// A client's bounded queue of whole messages.
#[derive(Debug)]
struct OutQueue {
    slots: VecDeque<Slot>,
    cap: usize,
    /// Bytes of the front message already written.
    front_sent: usize,
    sent: u64,
    dropped: u64,
    /// From a frame's `log_time` to its transform written whole.
    delay: LatencyHistogram,
}

impl OutQueue {
    fn new(cap: usize) -> OutQueue {
        OutQueue {
            slots: VecDeque::with_capacity(cap),
            cap,
            front_sent: 0,
            sent: 0,
            dropped: 0,
            delay: LatencyHistogram::default(),
        }
    }

    /// Queues `slot`; a full queue drops its oldest message not partly written.
    fn push(&mut self, slot: Slot) {
        if self.slots.len() >= self.cap {
            let at = usize::from(self.front_sent > 0);
            if self.slots.remove(at).is_some() {
                self.dropped += 1;
            }
        }
        self.slots.push_back(slot);
    }

    /// Writes what `w` takes without blocking; `Err` ends the client.
    fn flush(&mut self, w: &mut impl std::io::Write, now_ns: u64) -> std::io::Result<()> {
        while let Some(front) = self.slots.front() {
            let rest = front.bytes().get(self.front_sent..).unwrap_or(&[]);
            match w.write(rest) {
                Ok(0) => return Err(ErrorKind::WriteZero.into()),
                Ok(n) if n == rest.len() => {
                    if front.log_time() > 0 {
                        self.delay.add(Duration::from_nanos(
                            now_ns.saturating_sub(front.log_time()),
                        ));
                    }
                    self.slots.pop_front();
                    self.front_sent = 0;
                    self.sent += 1;
                }
                Ok(n) => self.front_sent += n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(()),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }
}

impl Client {
    fn summary(&self, closed: Option<String>) -> ClientSummary {
        ClientSummary {
            peer: self.peer,
            sent: self.out.sent,
            dropped: self.out.dropped,
            delay_p50: self.out.delay.quantile(0.5),
            delay_p99: self.out.delay.quantile(0.99),
            closed,
        }
    }
}

/// Keeps the kernel's send buffer of a client small, so that a stalled client's backlog is
/// bounded by its queue (oldest dropped) rather than by megabytes of socket buffer.
fn limit_send_buffer(stream: &TcpStream) {
    let size = CLIENT_SNDBUF;
    if let Err(e) = nix::sys::socket::setsockopt(stream, nix::sys::socket::sockopt::SndBuf, &size) {
        tracing::debug!("SO_SNDBUF: {e}");
    }
}

struct ServerThread {
    listener: TcpListener,
    wake: UnixStream,
    rx: Receiver<Item>,
    shared: Arc<Shared>,
    encoder: IgtlEncoder,
    messages: FrameMessages,
    clients: Vec<Client>,
    queue: usize,
    summary: IgtlSummary,
    read_buf: Vec<u8>,
}

impl ServerThread {
    fn run(&mut self) -> IgtlSummary {
        while !self.shared.stop.load(Ordering::SeqCst) {
            let readable = self.wait();
            self.drain_wake();
            self.frames();
            self.accept();
            self.read_clients(&readable);
            self.flush_clients();
        }
        for c in std::mem::take(&mut self.clients) {
            self.summary.sent += c.out.sent;
            self.summary.per_client.push(c.summary(None));
        }
        self.summary.frames = self.encoder.stats().frames;
        std::mem::take(&mut self.summary)
    }

    /// Sleeps until a socket is ready or a frame comes; returns which clients are readable.
    fn wait(&mut self) -> Vec<bool> {
        self.shared.asleep.store(true, Ordering::SeqCst);
        let n = self.clients.len();
        let mut readable = vec![false; n];
        if !self.rx.is_empty() || self.shared.stop.load(Ordering::SeqCst) {
            self.shared.asleep.store(false, Ordering::SeqCst);
            // Frames first; clients are read anyway (non-blocking).
            readable.iter_mut().for_each(|r| *r = true);
            return readable;
        }
        let mut fds = Vec::with_capacity(n + 2);
        fds.push(PollFd::new(self.wake.as_fd(), PollFlags::POLLIN));
        fds.push(PollFd::new(self.listener.as_fd(), PollFlags::POLLIN));
        for c in &self.clients {
            let mut flags = PollFlags::POLLIN;
            if !c.out.slots.is_empty() {
                flags |= PollFlags::POLLOUT;
            }
            fds.push(PollFd::new(c.stream.as_fd(), flags));
        }
        let _ = poll(&mut fds, PollTimeout::from(POLL_MS));
        self.shared.asleep.store(false, Ordering::SeqCst);
        for (r, fd) in readable.iter_mut().zip(fds.iter().skip(2)) {
            *r = fd.revents().is_some_and(|e| {
                e.intersects(PollFlags::POLLIN | PollFlags::POLLHUP | PollFlags::POLLERR)
            });
        }
        readable
    }

    fn drain_wake(&mut self) {
        let mut buf = [0u8; 64];
        while matches!((&self.wake).read(&mut buf), Ok(n) if n > 0) {}
    }

    /// Encodes the frames waiting and queues their messages for every client.
    fn frames(&mut self) {
        while let Ok(item) = self.rx.try_recv() {
            self.encoder
                .encode(&item.raw, item.corrected.as_ref(), &mut self.messages);
            for c in &mut self.clients {
                for slot in self.messages.slots() {
                    c.out.push(*slot);
                }
            }
        }
    }

    fn accept(&mut self) {
        loop {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    if let Err(e) = stream.set_nonblocking(true) {
                        tracing::warn!("OpenIGTLink client {peer}: {e}; closed");
                        continue;
                    }
                    let _ = stream.set_nodelay(true);
                    limit_send_buffer(&stream);
                    tracing::info!("OpenIGTLink client {peer} connected");
                    self.summary.clients += 1;
                    self.clients.push(Client {
                        stream,
                        peer,
                        out: OutQueue::new(self.queue),
                        decoder: Decoder::with_options(
                            DecoderOptions::default().with_max_body(MAX_CLIENT_BODY),
                        ),
                    });
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    if e.kind() != ErrorKind::WouldBlock {
                        tracing::warn!("OpenIGTLink accept: {e}");
                    }
                    return;
                }
            }
        }
    }

    /// Reads every readable client; closes those that ended or sent something malformed.
    fn read_clients(&mut self, readable: &[bool]) {
        let mut i = 0;
        while i < self.clients.len() {
            let ready = readable.get(i).copied().unwrap_or(true);
            let outcome = if ready { self.read_client(i) } else { Ok(()) };
            match outcome {
                Ok(()) => i += 1,
                Err(why) => self.close(i, why),
            }
        }
    }

    fn read_client(&mut self, i: usize) -> Result<(), String> {
        let Some(c) = self.clients.get_mut(i) else {
            return Ok(());
        };
        loop {
            match c.stream.read(&mut self.read_buf) {
                Ok(0) => return Err("disconnected".into()),
                Ok(n) => c.decoder.push(self.read_buf.get(..n).unwrap_or(&[])),
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(format!("read failed: {e}")),
            }
        }
        let mut replies: Vec<Slot> = Vec::new();
        loop {
            let message = match c.decoder.next_message() {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(e) => return Err(format!("malformed message ({e}); closed")),
            };
            let name = message.header.device_name;
            let body = message.body();
            let envelope = self.encoder.envelope(name, message.header.timestamp);
            let reply = match body {
                Ok(Body::GetCapability) => {
                    let types = capability_types();
                    Slot::encode(&envelope, &Capability::new(&types)).ok()
                }
                Ok(Body::GetStatus) => {
                    let status = Status {
                        code: StatusCode::OK,
                        subcode: 0,
                        error_name: emcal_igtl::Name::EMPTY,
                        message: "emcal proxy",
                    };
                    Slot::encode(&envelope, &status).ok()
                }
                Err(e) => {
                    return Err(format!(
                        "malformed {} message ({e}); closed",
                        message.header.type_name.as_str()
                    ));
                }
                Ok(_) => {
                    tracing::debug!(
                        "OpenIGTLink client {}: {} ignored",
                        c.peer,
                        message.header.type_name.as_str()
                    );
                    None
                }
            };
            replies.extend(reply);
        }
        for r in replies {
            c.out.push(r);
        }
        Ok(())
    }

    fn flush_clients(&mut self) {
        let now_ns = wall_ns();
        let mut i = 0;
        while i < self.clients.len() {
            let r = self
                .clients
                .get_mut(i)
                .map_or(Ok(()), |c| c.out.flush(&mut c.stream, now_ns));
            match r {
                Ok(()) => i += 1,
                Err(e) => self.close(i, format!("write failed: {e}")),
            }
        }
    }

    fn close(&mut self, i: usize, why: String) {
        if i >= self.clients.len() {
            return;
        }
        let c = self.clients.swap_remove(i);
        if why == "disconnected" {
            tracing::info!("OpenIGTLink client {} disconnected", c.peer);
        } else {
            tracing::warn!("OpenIGTLink client {}: {why}", c.peer);
        }
        self.summary.sent += c.out.sent;
        self.summary.per_client.push(c.summary(Some(why)));
    }
}

/// Wall-clock ns since the Unix epoch (the clock of `log_time`).
fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// The types the server sends.
fn capability_types() -> [TypeName; 2] {
    [
        TypeName::new("TRANSFORM").unwrap_or(TypeName::EMPTY),
        TypeName::new("STATUS").unwrap_or(TypeName::EMPTY),
    ]
}

/// `--igtl-version`: 1 or 2.
pub fn parse_version(text: &str) -> Result<HeaderVersion, String> {
    match text {
        "1" => Ok(HeaderVersion::V1),
        "2" => Ok(HeaderVersion::V2),
        _ => Err(format!("the header version is 1 or 2, not {text}")),
    }
}

/// The summary's lines.
pub fn summary_lines(s: &IgtlSummary) -> Vec<String> {
    let mut lines = vec![format!(
        "OpenIGTLink: {} clients served, {} messages sent over {} frames, {} frames dropped \
         before the server thread",
        s.clients, s.sent, s.frames, s.feed_dropped
    )];
    for c in &s.per_client {
        let us = |d: Option<Duration>| d.map_or("-".to_owned(), |d| d.as_micros().to_string());
        lines.push(format!(
            "OpenIGTLink client {}: {} messages sent, {} dropped, delay (µs) p50 {} p99 {} ({})",
            c.peer,
            c.sent,
            c.dropped,
            us(c.delay_p50),
            us(c.delay_p99),
            c.closed.as_deref().unwrap_or("connected at the end")
        ));
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A socket that takes `room` bytes, then would block.
    struct Tight {
        room: usize,
        got: Vec<u8>,
    }

    impl std::io::Write for Tight {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            if self.room == 0 {
                return Err(ErrorKind::WouldBlock.into());
            }
            let n = buf.len().min(self.room);
            self.room -= n;
            self.got.extend_from_slice(&buf[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn slot(tag: u8) -> Slot {
        Slot::from_bytes(&[tag; 100]).unwrap()
    }

    #[test]
    fn full_queue_drops_the_oldest_whole_message() {
        let mut q = OutQueue::new(3);
        let mut w = Tight {
            room: 150,
            got: Vec::new(),
        };
        for tag in 1..=3 {
            q.push(slot(tag));
        }
        // One and a half messages go out; the second is partly written.
        q.flush(&mut w, 0).unwrap();
        assert_eq!((q.sent, q.front_sent), (1, 50));
        for tag in 4..=6 {
            q.push(slot(tag));
        }
        // 2 (partly written) stays; 3 and 4 were dropped for 5 and 6... in order.
        assert_eq!(q.dropped, 2);
        w.room = 10_000;
        q.flush(&mut w, 0).unwrap();
        assert_eq!(q.sent, 4);
        let tags: Vec<u8> = w.got.chunks(100).map(|c| c[0]).collect();
        assert_eq!(tags, [1, 2, 5, 6]);
        assert!(w.got.chunks(100).all(|c| c.iter().all(|&b| b == c[0])));
    }
}
