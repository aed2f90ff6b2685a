//! A scripted [`Transport`] for tests: each expected command comes with the reply chunks the
//! "device" sends after it (in as many reads as there are chunks, which is how partial reads are
//! tested). Nothing sleeps: a read with nothing scripted waits out its timeout, so keep timeouts
//! short in tests of silence.

use std::collections::VecDeque;
use std::io;
use std::time::Duration;

use super::{Request, Transport};

/// One scripted exchange.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Step {
    /// A command to expect (`None`: any) and the chunks that answer it.
    Command(Option<Vec<u8>>, Vec<Vec<u8>>),
    /// A break, and the chunks that answer it.
    Break(Vec<Vec<u8>>),
}

/// What the client did to the mock, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MockEvent {
    /// Bytes written.
    Wrote(Vec<u8>),
    /// The port rate was set.
    Baud(u32),
    /// A break was sent.
    Break,
    /// Pending input was discarded.
    ClearInput,
    /// The client waited this long.
    Sleep(Duration),
}

/// The scripted transport.
#[derive(Debug, Default)]
pub struct MockTransport {
    script: VecDeque<Step>,
    pending: VecDeque<Vec<u8>>,
    events: Vec<MockEvent>,
    now_ns: u64,
}

impl MockTransport {
    /// An empty script.
    pub fn new() -> MockTransport {
        MockTransport::default()
    }

    /// Expects exactly `command` next and answers it with `chunks`.
    pub fn expect(&mut self, command: &[u8], chunks: &[&[u8]]) -> &mut Self {
        self.script.push_back(Step::Command(
            Some(command.to_vec()),
            chunks.iter().map(|c| c.to_vec()).collect(),
        ));
        self
    }

    /// Expects `request`, encoded, next and answers it with `chunks`.
    pub fn expect_request<R: Request>(&mut self, request: &R, chunks: &[&[u8]]) -> &mut Self {
        let mut bytes = Vec::new();
        request.encode(&mut bytes);
        self.expect(&bytes, chunks)
    }

    /// Answers the next command, whatever it is, with `chunks` (none: silence).
    pub fn answer_any(&mut self, chunks: &[&[u8]]) -> &mut Self {
        self.script.push_back(Step::Command(
            None,
            chunks.iter().map(|c| c.to_vec()).collect(),
        ));
        self
    }

    /// Expects a break next and answers it with `chunks`.
    pub fn expect_break(&mut self, chunks: &[&[u8]]) -> &mut Self {
        self.script
            .push_back(Step::Break(chunks.iter().map(|c| c.to_vec()).collect()));
        self
    }

    /// Bytes that arrive before the next command (stale input the client should discard).
    pub fn stale(&mut self, bytes: &[u8]) -> &mut Self {
        self.pending.push_back(bytes.to_vec());
        self
    }

    /// Everything the client did.
    pub fn events(&self) -> &[MockEvent] {
        &self.events
    }

    /// The commands written, in order.
    pub fn written(&self) -> Vec<Vec<u8>> {
        self.events
            .iter()
            .filter_map(|e| match e {
                MockEvent::Wrote(b) => Some(b.clone()),
                _ => None,
            })
            .collect()
    }

    /// Whether every scripted step has happened.
    pub fn is_done(&self) -> bool {
        self.script.is_empty()
    }
}

impl Transport for MockTransport {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.events.push(MockEvent::Wrote(bytes.to_vec()));
        match self.script.pop_front() {
            Some(Step::Command(expected, chunks)) => {
                if let Some(e) = expected
                    && e != bytes
                {
                    return Err(io::Error::other(format!(
                        "the mock expected {:?}, got {:?}",
                        String::from_utf8_lossy(&e),
                        String::from_utf8_lossy(bytes)
                    )));
                }
                self.pending.extend(chunks);
                Ok(())
            }
            Some(step @ Step::Break(_)) => {
                self.script.push_front(step);
                Err(io::Error::other("the mock expected a break"))
            }
            None => Ok(()),
        }
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        let Some(mut chunk) = self.pending.pop_front() else {
            std::thread::sleep(timeout);
            return Ok(0);
        };
        let n = chunk.len().min(buf.len());
        if let Some(dst) = buf.get_mut(..n) {
            dst.copy_from_slice(chunk.get(..n).unwrap_or_default());
        }
        if n < chunk.len() {
            self.pending.push_front(chunk.split_off(n));
        }
        self.now_ns += 1_000;
        Ok(n)
    }

    fn set_baud(&mut self, bps: u32) -> io::Result<()> {
        self.events.push(MockEvent::Baud(bps));
        Ok(())
    }

    fn send_break(&mut self, _length: Duration) -> io::Result<()> {
        self.events.push(MockEvent::Break);
        self.pending.clear();
        match self.script.pop_front() {
            Some(Step::Break(chunks)) => {
                self.pending.extend(chunks);
                Ok(())
            }
            Some(other) => {
                self.script.push_front(other);
                Ok(())
            }
            None => Ok(()),
        }
    }

    fn clear_input(&mut self) -> io::Result<()> {
        self.events.push(MockEvent::ClearInput);
        self.pending.clear();
        Ok(())
    }

    fn sleep(&mut self, d: Duration) {
        self.events.push(MockEvent::Sleep(d));
    }

    fn now_ns(&self) -> u64 {
        self.now_ns
    }
}
