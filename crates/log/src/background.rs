//! [`BackgroundWriter`]: a logger thread behind a bounded queue that never blocks its caller.
//!
//! The queue is drained by the logger on its own timer (every [`BackgroundOptions::poll_interval`]),
//! not on every record: a `try_*` call is a copy into the preallocated queue and makes no system
//! call, so the proxy's per-frame path does not wake a second thread (`futex`) for each record it
//! logs. The caller wakes the logger early only when the queue is an eighth full, and at the end;
//! a logger that found that much keeps draining without sleeping.

use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};

use crate::schema::{Event, FrameRecord, FrameTopic, SerialDirection};
use crate::writer::LogWriter;
use crate::{Error, Result};

/// Largest run of serial bytes one queued record holds; longer runs are split.
pub const SERIAL_CHUNK: usize = 256;

/// Options of a [`BackgroundWriter`].
#[derive(Debug, Clone)]
pub struct BackgroundOptions {
    /// Records the queue holds (preallocated; each is about 1.7 kB).
    pub capacity: usize,
    /// How often the logger thread wakes to drain the queue and close an old chunk (the callers
    /// wake it earlier only when the queue is an eighth full).
    pub poll_interval: Duration,
    /// Called once, on the logger thread, the moment a write error stops it (disk full, an
    /// unwritable file), so that the owner can warn at once rather than at the end.
    pub on_failure: Option<fn(&Error)>,
}

impl Default for BackgroundOptions {
    fn default() -> Self {
        BackgroundOptions {
            capacity: 4096,
            poll_interval: Duration::from_millis(100),
            on_failure: None,
        }
    }
}

impl BackgroundOptions {
    /// Sets [`BackgroundOptions::capacity`] (at least 1).
    pub fn with_capacity(mut self, capacity: usize) -> Self {
        self.capacity = capacity.max(1);
        self
    }
    /// Sets [`BackgroundOptions::poll_interval`].
    pub fn with_poll_interval(mut self, interval: Duration) -> Self {
        self.poll_interval = interval;
        self
    }
    /// Sets [`BackgroundOptions::on_failure`].
    pub fn with_on_failure(mut self, hook: fn(&Error)) -> Self {
        self.on_failure = Some(hook);
        self
    }
}

/// What a [`BackgroundWriter`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WriterStats {
    /// Records written (frames, serial pieces, events; Foxglove mirrors not counted).
    pub written: u64,
    /// Records dropped because the queue was full or the logger had stopped.
    pub dropped: u64,
    /// `records_dropped` events the logger wrote.
    pub drop_events: u64,
    /// Records refused because they broke the contract (e.g. a NaN coordinate); not written.
    pub rejected: u64,
}

// Every queued record is fixed-size on purpose: boxing the frame would allocate per frame.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy)]
enum Item {
    Frame(FrameTopic, FrameRecord),
    Serial {
        direction: SerialDirection,
        log_time: u64,
        len: usize,
        bytes: [u8; SERIAL_CHUNK],
    },
    Event(u64, Event),
}

impl Item {
    fn log_time(&self) -> u64 {
        match self {
            Item::Frame(_, f) => f.log_time,
            Item::Serial { log_time, .. } | Item::Event(log_time, _) => *log_time,
        }
    }
}

enum Control {
    Metadata(String, BTreeMap<String, String>),
    Attachment {
        log_time: u64,
        name: String,
        media_type: String,
        data: Vec<u8>,
    },
}

#[derive(Debug, Default)]
struct Shared {
    written: AtomicU64,
    dropped: AtomicU64,
    drop_events: AtomicU64,
    rejected: AtomicU64,
    failed: AtomicBool,
}

/// Logs from a dedicated thread. The `try_*` methods copy a fixed-size record into a
/// preallocated bounded queue and return at once: they never block and never allocate. When the
/// queue is full the record is dropped and counted; once the queue has drained to half its
/// capacity the logger writes a [`Event::RecordsDropped`] event with the count. The logger thread
/// closes a chunk at least every second (see [`LogWriter`]). [`BackgroundWriter::finish`] writes
/// the summary and returns the counts, or the write error that stopped the logger.
pub struct BackgroundWriter {
    items: Option<Sender<Item>>,
    control: Option<Sender<Control>>,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<Result<()>>>,
    /// Queue length at which a caller wakes the logger before its timer (an eighth of capacity).
    wake_at: usize,
}

impl std::fmt::Debug for BackgroundWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BackgroundWriter")
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl BackgroundWriter {
    /// Moves `writer` to a new logger thread.
    pub fn spawn<W>(writer: LogWriter<W>, options: BackgroundOptions) -> Result<Self>
    where
        W: Write + Seek + Send + 'static,
    {
        let capacity = options.capacity.max(1);
        let (items, items_rx) = crossbeam_channel::bounded(capacity);
        let (control, control_rx) = crossbeam_channel::bounded(64);
        let shared = Arc::new(Shared::default());
        let thread_shared = Arc::clone(&shared);
        let poll = options.poll_interval;
        let on_failure = options.on_failure;
        let thread = std::thread::Builder::new()
            .name("emcal-log".to_owned())
            .spawn(move || {
                let result = run(
                    writer,
                    &items_rx,
                    &control_rx,
                    &thread_shared,
                    capacity,
                    poll,
                );
                if let Err(e) = &result {
                    if let Some(hook) = on_failure {
                        hook(e);
                    }
                    thread_shared.failed.store(true, Ordering::SeqCst);
                }
                result
            })
            .map_err(|e| Error::Thread(e.to_string()))?;
        Ok(BackgroundWriter {
            items: Some(items),
            control: Some(control),
            shared,
            thread: Some(thread),
            wake_at: (capacity / 8).max(1),
        })
    }

    /// Wakes the logger thread before its timer (no system call unless it is asleep).
    fn wake(&self) {
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
    }

    fn push(&self, item: Item) -> bool {
        let sent = match &self.items {
            Some(tx) => match tx.try_send(item) {
                Ok(()) => {
                    if tx.len() >= self.wake_at {
                        self.wake();
                    }
                    true
                }
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
            },
            None => false,
        };
        if !sent {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        }
        sent
    }

    /// Queues a tracker frame (and, per the writer's options, its Foxglove mirror); `false` if it
    /// was dropped.
    pub fn try_frame(&self, topic: FrameTopic, frame: FrameRecord) -> bool {
        self.push(Item::Frame(topic, frame))
    }

    /// Queues raw serial bytes, split into records of [`SERIAL_CHUNK`] bytes with the same
    /// `log_time`; `false` if any piece was dropped.
    pub fn try_serial(&self, direction: SerialDirection, log_time: u64, bytes: &[u8]) -> bool {
        let mut all = true;
        for piece in bytes.chunks(SERIAL_CHUNK) {
            let mut buf = [0u8; SERIAL_CHUNK];
            if let Some(dst) = buf.get_mut(..piece.len()) {
                dst.copy_from_slice(piece);
            }
            all &= self.push(Item::Serial {
                direction,
                log_time,
                len: piece.len(),
                bytes: buf,
            });
        }
        all
    }

    /// Queues a session event; `false` if it was dropped.
    pub fn try_event(&self, log_time: u64, event: Event) -> bool {
        self.push(Item::Event(log_time, event))
    }

    /// Queues a metadata record (allocates; not for the per-frame path). `false` if its small
    /// queue was full or the logger stopped.
    pub fn try_metadata(&self, name: &str, map: BTreeMap<String, String>) -> bool {
        let sent = self
            .control
            .as_ref()
            .is_some_and(|tx| tx.try_send(Control::Metadata(name.to_owned(), map)).is_ok());
        self.wake();
        sent
    }

    /// Queues an attachment (allocates; not for the per-frame path). `false` if its small queue
    /// was full or the logger stopped.
    pub fn try_attachment(
        &self,
        log_time: u64,
        name: &str,
        media_type: &str,
        data: Vec<u8>,
    ) -> bool {
        let sent = self.control.as_ref().is_some_and(|tx| {
            tx.try_send(Control::Attachment {
                log_time,
                name: name.to_owned(),
                media_type: media_type.to_owned(),
                data,
            })
            .is_ok()
        });
        self.wake();
        sent
    }

    /// Counters so far.
    pub fn stats(&self) -> WriterStats {
        WriterStats {
            written: self.shared.written.load(Ordering::Relaxed),
            dropped: self.shared.dropped.load(Ordering::Relaxed),
            drop_events: self.shared.drop_events.load(Ordering::Relaxed),
            rejected: self.shared.rejected.load(Ordering::Relaxed),
        }
    }

    /// Whether the logger stopped on a write error (records are then dropped and counted).
    pub fn failed(&self) -> bool {
        self.shared.failed.load(Ordering::SeqCst)
    }

    /// Stops the logger after it has written everything queued, finishes the log (summary and
    /// index) and returns the counts; the error that stopped the logger, if any.
    pub fn finish(mut self) -> Result<WriterStats> {
        self.stop()?;
        Ok(self.stats())
    }

    fn stop(&mut self) -> Result<()> {
        self.items = None;
        self.control = None;
        self.wake();
        match self.thread.take() {
            Some(handle) => handle
                .join()
                .map_err(|_| Error::Thread("the logger thread panicked".to_owned()))?,
            None => Ok(()),
        }
    }
}

impl Drop for BackgroundWriter {
    fn drop(&mut self) {
        // Finish the log even when the owner forgot to; errors have nowhere to go here.
        let _ = self.stop();
    }
}

fn write_item<W: Write + Seek>(writer: &mut LogWriter<W>, item: &Item) -> Result<()> {
    match item {
        Item::Frame(topic, frame) => writer.frame(*topic, frame),
        Item::Serial {
            direction,
            log_time,
            len,
            bytes,
        } => writer.serial(*direction, *log_time, bytes.get(..*len).unwrap_or(&[])),
        Item::Event(log_time, event) => writer.event(*log_time, event),
    }
}

fn write_control<W: Write + Seek>(writer: &mut LogWriter<W>, control: Control) -> Result<()> {
    match control {
        Control::Metadata(name, map) => writer.metadata(&name, &map),
        Control::Attachment {
            log_time,
            name,
            media_type,
            data,
        } => writer.attachment(log_time, &name, &media_type, &data),
    }
}

fn report_drops<W: Write + Seek>(
    writer: &mut LogWriter<W>,
    shared: &Shared,
    reported: &mut u64,
    log_time: u64,
) -> Result<()> {
    let dropped = shared.dropped.load(Ordering::Relaxed);
    if dropped > *reported {
        writer.event(
            log_time,
            &Event::RecordsDropped {
                count: dropped - *reported,
            },
        )?;
        *reported = dropped;
        shared.drop_events.fetch_add(1, Ordering::Relaxed);
    }
    Ok(())
}

fn run<W: Write + Seek>(
    mut writer: LogWriter<W>,
    items: &Receiver<Item>,
    control: &Receiver<Control>,
    shared: &Shared,
    capacity: usize,
    poll: Duration,
) -> Result<()> {
    let mut reported = 0u64;
    let mut last_log_time = 0u64;
    loop {
        while let Ok(c) = control.try_recv() {
            write_control(&mut writer, c)?;
        }
        // Everything queued since the last wake; the callers never wait for this thread.
        let mut drained = 0usize;
        let open = loop {
            match items.try_recv() {
                Ok(item) => {
                    drained += 1;
                    last_log_time = last_log_time.max(item.log_time());
                    match write_item(&mut writer, &item) {
                        Ok(()) => {
                            shared.written.fetch_add(1, Ordering::Relaxed);
                        }
                        // A record that breaks the contract is refused, the log goes on.
                        Err(Error::InvalidRecord { .. } | Error::TooManyTools { .. }) => {
                            shared.rejected.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => return Err(e),
                    }
                    if items.len() <= capacity / 2 {
                        report_drops(&mut writer, shared, &mut reported, last_log_time)?;
                    }
                }
                Err(TryRecvError::Empty) => break true,
                Err(TryRecvError::Disconnected) => break false,
            }
        };
        if !open {
            break;
        }
        report_drops(&mut writer, shared, &mut reported, last_log_time)?;
        writer.maybe_flush(Instant::now())?;
        // A busy queue is drained again at once; otherwise sleep until the timer or a caller's
        // wake (an eighth-full queue, a control record, the end).
        if drained < (capacity / 8).max(1) {
            std::thread::park_timeout(poll);
        }
    }
    while let Ok(c) = control.try_recv() {
        write_control(&mut writer, c)?;
    }
    report_drops(&mut writer, shared, &mut reported, last_log_time)?;
    writer.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::{AURORA_FRAMES, EVENTS, SERIAL, SerialMessage};
    use crate::test_util::{FailingSink, em_frame};
    use crate::{LogOptions, LogReader, Message};
    use std::fs::File;
    use std::io::{BufWriter, Cursor};

    /// A file sink that sleeps on every write: a disk that cannot keep up.
    struct SlowFile {
        file: BufWriter<File>,
        delay: Duration,
    }
    impl Write for SlowFile {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            std::thread::sleep(self.delay);
            self.file.write(buf)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            self.file.flush()
        }
    }
    impl Seek for SlowFile {
        fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
            self.file.seek(pos)
        }
    }

    fn read_messages(path: &std::path::Path) -> Vec<Message> {
        LogReader::open(path)
            .unwrap()
            .collect::<Result<_>>()
            .unwrap()
    }

    #[test]
    fn logs_frames_serial_events_metadata_in_the_background() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bg.mcap");
        let writer = LogWriter::create(&path, LogOptions::default().with_foxglove(false)).unwrap();
        let bg = BackgroundWriter::spawn(writer, BackgroundOptions::default()).unwrap();
        assert!(bg.try_metadata("emcal.session", BTreeMap::new()));
        for i in 0..100u64 {
            assert!(bg.try_frame(FrameTopic::AuroraFrames, em_frame(i * 25_000_000, i as u32)));
        }
        let long: Vec<u8> = (0..=255u8).cycle().take(SERIAL_CHUNK * 2 + 10).collect();
        assert!(bg.try_serial(SerialDirection::FromDevice, 5, &long));
        assert!(bg.try_event(6, Event::ClientDisconnected));
        let stats = bg.finish().unwrap();
        assert_eq!(
            stats,
            WriterStats {
                written: 104,
                dropped: 0,
                drop_events: 0,
                rejected: 0
            }
        );
        let messages = read_messages(&path);
        assert_eq!(
            messages
                .iter()
                .filter(|m| m.topic() == AURORA_FRAMES)
                .count(),
            100
        );
        let serial: Vec<u8> = messages
            .iter()
            .filter(|m| m.topic() == SERIAL)
            .flat_map(|m| {
                SerialMessage::decode(m.topic(), m.log_time, &m.data)
                    .unwrap()
                    .bytes
            })
            .collect();
        assert_eq!(serial, long, "split runs join back in order");
        assert_eq!(messages.iter().filter(|m| m.topic() == SERIAL).count(), 3);
        assert!(
            mcap::Summary::read(&std::fs::read(&path).unwrap())
                .unwrap()
                .is_some(),
            "finished with a summary"
        );
    }

    #[test]
    fn full_queue_drops_counts_and_reports_never_blocks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("slow.mcap");
        let sink = SlowFile {
            file: BufWriter::new(File::create(&path).unwrap()),
            delay: Duration::from_millis(2),
        };
        // Unbuffered chunk writes: every message reaches the slow sink.
        let writer = LogWriter::new(
            sink,
            LogOptions::default().with_compression(crate::Compression::None),
        )
        .unwrap();
        let bg =
            BackgroundWriter::spawn(writer, BackgroundOptions::default().with_capacity(4)).unwrap();
        let total = 400u64;
        let mut refused = 0;
        for i in 0..total {
            // A non-blocking API: a blocking queue would never refuse anything here.
            if !bg.try_frame(FrameTopic::AuroraFrames, em_frame(i * 1_000_000, i as u32)) {
                refused += 1;
            }
        }
        let live = bg.stats();
        assert_eq!(live.dropped, refused);
        assert!(
            refused > total / 2,
            "only {refused} of {total} dropped behind a 2 ms/write sink"
        );
        let stats = bg.finish().unwrap();
        assert_eq!(stats.written + stats.dropped, total);
        assert!(stats.drop_events >= 1);
        let messages = read_messages(&path);
        let frames = messages
            .iter()
            .filter(|m| m.topic() == AURORA_FRAMES)
            .count() as u64;
        assert_eq!(frames, stats.written);
        let reported: u64 = messages
            .iter()
            .filter(|m| m.topic() == EVENTS)
            .map(
                |m| match Event::decode(m.topic(), m.log_time, &m.data).unwrap() {
                    Event::RecordsDropped { count } => count,
                    other => panic!("{other:?}"),
                },
            )
            .sum();
        assert_eq!(reported, stats.dropped, "every drop is reported in the log");
    }

    #[test]
    fn write_failure_stops_the_logger_with_an_error_and_callers_go_on() {
        static HOOK_CALLS: AtomicU64 = AtomicU64::new(0);
        let sink = FailingSink::new(4_000);
        let writer = LogWriter::new(sink, LogOptions::default().with_chunk_size(256)).unwrap();
        let options = BackgroundOptions::default()
            .with_capacity(8)
            .with_on_failure(|_| {
                HOOK_CALLS.fetch_add(1, Ordering::SeqCst);
            });
        let bg = BackgroundWriter::spawn(writer, options).unwrap();
        let mut i = 0u64;
        while !bg.failed() && i < 1_000_000 {
            let _ = bg.try_frame(FrameTopic::AuroraFrames, em_frame(i, i as u32));
            i += 1;
            if i.is_multiple_of(64) {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        assert!(bg.failed(), "the budget must run out");
        assert_eq!(HOOK_CALLS.load(Ordering::SeqCst), 1, "warned at once, once");
        // After the failure, calls still return at once, refusing (and counting) their records
        // once the logger thread is gone.
        let refused = (0..200).any(|_| {
            std::thread::sleep(Duration::from_millis(1));
            !bg.try_frame(FrameTopic::AuroraFrames, em_frame(0, 0))
        });
        assert!(refused);
        assert!(bg.stats().dropped >= 1);
        let err = bg.finish().unwrap_err();
        assert!(
            err.to_string().contains("disk full") || err.to_string().contains("MCAP"),
            "{err}"
        );
    }

    #[test]
    fn idle_logger_closes_its_chunk_within_about_a_second() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("idle.mcap");
        let writer = LogWriter::create(&path, LogOptions::default()).unwrap();
        let bg = BackgroundWriter::spawn(writer, BackgroundOptions::default()).unwrap();
        // Three frames within 50 ms of log time: no log-time rule closes their chunk.
        for i in 0..3u64 {
            assert!(bg.try_frame(FrameTopic::AuroraFrames, em_frame(i * 25_000_000, i as u32)));
        }
        std::thread::sleep(Duration::from_millis(1300));
        // The log is still open (as if the process were killed now): the frames are on disk.
        let on_disk = std::fs::read(&path).unwrap();
        let mut reader = LogReader::new(Cursor::new(&on_disk[..]), Default::default());
        let frames = reader
            .by_ref()
            .filter(|m| m.as_ref().is_ok_and(|m| m.topic() == AURORA_FRAMES))
            .count();
        assert_eq!(frames, 3);
        assert!(reader.truncation().is_some());
        bg.finish().unwrap();
    }

    #[test]
    fn invalid_records_are_refused_and_logging_goes_on() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nan.mcap");
        let writer = LogWriter::create(&path, LogOptions::default()).unwrap();
        let bg = BackgroundWriter::spawn(writer, BackgroundOptions::default()).unwrap();
        let mut bad = em_frame(1, 1);
        bad.tools_mut()[0].t[1] = f64::NAN;
        assert!(bg.try_frame(FrameTopic::AuroraFrames, bad));
        assert!(bg.try_frame(FrameTopic::AuroraFrames, em_frame(2, 2)));
        let stats = bg.finish().unwrap();
        assert_eq!((stats.written, stats.rejected), (1, 1));
        assert_eq!(
            read_messages(&path)
                .iter()
                .filter(|m| m.topic() == AURORA_FRAMES)
                .count(),
            1
        );
    }
}
