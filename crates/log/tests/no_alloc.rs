//! The real-time path allocates nothing: `BackgroundWriter::try_*` on the caller's thread.
//!
//! A global allocator counts the allocations made by each thread (a thread-local counter), so
//! the logger thread's own work (JSON encoding, compression) does not count.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use emcal_log::{
    BackgroundOptions, BackgroundWriter, Event, FrameRecord, FrameTopic, LogOptions, LogWriter,
    Port, SerialDirection, ToolSample,
};

struct PerThread;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator and only counts.
unsafe impl GlobalAlloc for PerThread {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: PerThread = PerThread;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn try_methods_do_not_allocate() {
    let dir = tempfile::tempdir().unwrap();
    let writer = LogWriter::create(dir.path().join("rt.mcap"), LogOptions::default()).unwrap();
    // A small queue, so that both the accepted and the dropped paths are taken.
    let bg =
        BackgroundWriter::spawn(writer, BackgroundOptions::default().with_capacity(16)).unwrap();
    let mut frame = FrameRecord::new(0);
    frame
        .push(ToolSample::ok(
            0x0A,
            [1.0, 0.0, 0.0, 0.0],
            [1.0, 2.0, 3.0],
            0.05,
            0x31,
            0,
        ))
        .unwrap();
    frame.push(ToolSample::missing(0x0B, 0x11, 0)).unwrap();
    let reply = [b'A'; 700];

    let before = allocations();
    let mut accepted = 0u32;
    for n in 0..2_000u32 {
        frame.log_time = u64::from(n) * 25_000_000;
        if let Some(tool) = frame.tools_mut().first_mut() {
            tool.frame = Some(n);
        }
        accepted += u32::from(bg.try_frame(FrameTopic::AuroraFrames, frame));
        accepted += u32::from(bg.try_serial(SerialDirection::FromDevice, frame.log_time, &reply));
        accepted +=
            u32::from(bg.try_event(frame.log_time, Event::DeviceReset { port: Port::Aurora }));
    }
    let during = allocations() - before;
    let stats = bg.finish().unwrap();
    assert_eq!(during, 0, "the caller's thread allocated {during} times");
    assert!(accepted > 0);
    assert!(stats.written > 0);
}
