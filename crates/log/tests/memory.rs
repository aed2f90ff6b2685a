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

#[test]
fn reading_a_large_log_keeps_memory_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("large.mcap");
    let mut writer = LogWriter::create(
        &path,
        LogOptions::default().with_compression(emcal_log::Compression::None),
    )
    .unwrap();
    let mut frame = FrameRecord::new(0);
    for n in 0..FRAMES {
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
