//! Helpers shared by the unit tests.

use std::io::{Cursor, Seek, Write};

use crate::{FrameRecord, LogOptions, LogReader, LogWriter, Message, ReaderOptions, ToolSample};

/// An EM-like frame at `log_time` with one ok tool `0A` (frame number `n`) and one missing `0B`.
pub fn em_frame(log_time: u64, n: u32) -> FrameRecord {
    let x = f64::from(n);
    FrameRecord::from_tools(
        log_time,
        &[
            ToolSample::ok(
                0x0A,
                [0.9, 0.1 + x * 1e-6, -0.3, 0.3],
                [12.5 + x * 0.01, -3.25, -250.0 - x * 0.001],
                0.05,
                0x31,
                n,
            ),
            ToolSample::missing(0x0B, 0x11, n),
        ],
    )
    .expect("two tools fit")
}

/// Writes a log into memory with `f` and returns its bytes.
pub fn write_log(
    options: LogOptions,
    f: impl FnOnce(&mut LogWriter<Cursor<Vec<u8>>>) -> crate::Result<()>,
) -> Vec<u8> {
    let mut writer = LogWriter::new(Cursor::new(Vec::new()), options).expect("writer");
    f(&mut writer).expect("writes");
    writer.finish().expect("finish").into_inner()
}

/// Reads every message of `bytes`.
pub fn read_all(bytes: &[u8]) -> (Vec<Message>, LogReader<Cursor<&[u8]>>) {
    let mut reader = LogReader::new(Cursor::new(bytes), ReaderOptions::default());
    let messages = reader
        .by_ref()
        .collect::<crate::Result<Vec<_>>>()
        .expect("messages");
    (messages, reader)
}

/// A sink that fails every write once `budget` bytes are used ("disk full").
pub struct FailingSink {
    inner: Cursor<Vec<u8>>,
    budget: usize,
}

impl FailingSink {
    /// A sink that accepts `budget` bytes.
    pub fn new(budget: usize) -> Self {
        FailingSink {
            inner: Cursor::new(Vec::new()),
            budget,
        }
    }
}

impl Write for FailingSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.inner.get_ref().len() + buf.len() > self.budget {
            return Err(std::io::Error::other("disk full"));
        }
        self.inner.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for FailingSink {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}
