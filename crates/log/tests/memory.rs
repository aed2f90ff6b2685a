//! Reading streams: the reader's memory does not grow with the log.
//!
//! This test binary counts every heap allocation with a global allocator, writes a log of 60 000
//! frames with their Foxglove mirrors, uncompressed (about 40 MB), to a temporary file, and reads it back while
//! tracking the peak of live heap bytes. A reader that kept messages, chunks or the file in
//! memory would exceed the bound by far.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use emcal_log::{
    AURORA_FRAMES, FrameRecord, FrameStream, FrameTopic, LogOptions, LogReader, LogWriter,
    ReaderOptions, ToolSample,
};

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator and only adds bookkeeping.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            if new_size >= layout.size() {
                let live = LIVE.fetch_add(new_size - layout.size(), Ordering::Relaxed)
                    + (new_size - layout.size());
                PEAK.fetch_max(live, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
            }
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

const FRAMES: u32 = 60_000;
const READ_BOUND: usize = 8 * 1024 * 1024;

// Writes `frames` EM frames (two tools each, with Foxglove mirrors) to `path`.
fn write_large_log(path: &std::path::Path, frames: u32, compression: emcal_log::Compression) {
    let mut writer =
        LogWriter::create(path, LogOptions::default().with_compression(compression)).unwrap();
    let mut frame = FrameRecord::new(0);
    for n in 0..frames {
        frame.clear();
        frame.log_time = u64::from(n) * 25_000_000;
        let x = f64::from(n) * 1e-3;
        frame
            .push(ToolSample::ok(
                0x0A,
                [0.9, 0.1, -0.3, x.sin() * 0.3],
                [x, -x, 250.0 + x],
                0.05,
                0x31,
                n,
            ))
            .unwrap();
        frame.push(ToolSample::missing(0x0B, 0x11, n)).unwrap();
        writer.frame(FrameTopic::AuroraFrames, &frame).unwrap();
    }
    writer.finish().unwrap();
}

#[test]
fn reading_a_large_log_keeps_memory_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("large.mcap");
    write_large_log(&path, FRAMES, emcal_log::Compression::None);
    let file_len = std::fs::metadata(&path).unwrap().len();

    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let reader = LogReader::new(
        std::fs::File::open(&path).unwrap(),
        ReaderOptions::default(),
    );
    let mut stream = FrameStream::new(reader, &[AURORA_FRAMES]);
    let mut count = 0u32;
    let mut last_frame = None;
    for item in stream.by_ref() {
        let m = item.unwrap();
        last_frame = m.frame.tools[0].frame;
        count += 1;
    }
    let peak = PEAK.load(Ordering::Relaxed) - base;
    let stats = stream.reader().stats();
    assert_eq!(count, FRAMES);
    assert_eq!(last_frame, Some(FRAMES - 1));
    assert!(stream.reader().truncation().is_none());
    assert_eq!(stats.bytes_read, file_len);
    assert!(stats.largest_read <= 64 * 1024);
    // The messages alone, kept, would be several times the bound.
    assert!(
        stats.bytes_read > 4 * READ_BOUND as u64,
        "log too small to prove anything: {file_len}"
    );
    assert!(
        peak < READ_BOUND,
        "reader peak heap {peak} bytes for a {file_len}-byte log"
    );
    eprintln!(
        "log {file_len} bytes ({FRAMES} EM frames + Foxglove), reader peak heap {peak} bytes"
    );
}

fn vm_hwm_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

/// The contract's figure: a 1 GB log reads in well under 100 MB of resident memory (VmHWM, the
/// process's peak resident set, covering writing and reading). Slow, so ignored by default:
///
/// `EMCAL_LOG_GB_FRAMES=1500000 cargo test -p emcal-log --release --test memory -- --ignored --nocapture`
///
/// (1.5 million frames are about 1 GB uncompressed; the default is that. Measured: a 1.01 GB log,
/// VmHWM 22.7 MB, in a debug build.)
#[test]
#[ignore = "writes and reads a 1 GB log; run explicitly (see the doc comment)"]
fn a_1gb_log_reads_in_well_under_100_mb() {
    let frames: u32 = std::env::var("EMCAL_LOG_GB_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_500_000);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("gigabyte.mcap");
    write_large_log(&path, frames, emcal_log::Compression::None);
    let file_len = std::fs::metadata(&path).unwrap().len();
    let stream = FrameStream::open(&path, &[AURORA_FRAMES]).unwrap();
    let mut count = 0;
    for m in stream {
        m.unwrap();
        count += 1;
    }
    assert_eq!(count, frames as usize);
    let hwm = vm_hwm_kib();
    eprintln!("log {file_len} bytes, {count} frames read, VmHWM {hwm} kB");
    assert!(hwm < 100 * 1024, "peak resident {hwm} kB");
}
