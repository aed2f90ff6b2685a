//! The proxy's per-frame path allocates nothing after warm-up: BX and TX replies through the
//! [`Relay`] with the shipped calibration (wire rewrite, decode, both log records), in one piece
//! and byte by byte, with the command that asks for each.
//!
//! A global allocator counts the allocations made by this thread (a thread-local counter).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Instant;

use emcal_log::MonitorSpec;
use emcal_math::Calibration;
use emcal_ndi::Reply;
use emcal_ndi::codec::bx::{BxHandle, BxReply, HandleData};
use emcal_ndi::codec::tx::{TxData, TxHandle, TxReply};
use emcal_proxy::relay::DEFAULT_BAUD;
use emcal_proxy::{NullIo, Relay, RelayOptions};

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

/// A pose inside the shipped calibration's box, different per tool.
fn pose(i: usize) -> ([f64; 4], [f64; 3]) {
    let k = i as f64;
    (
        [0.5, 0.5, -0.5, 0.5],
        [-40.0 + 10.0 * k, 20.0 - 5.0 * k, -250.0 + 5.0 * k],
    )
}

fn bx(tools: usize) -> Vec<u8> {
    let handles = (0..tools)
        .map(|i| {
            let (q, t) = pose(i);
            BxHandle {
                handle: 0x0A + i as u8,
                data: HandleData::Valid {
                    q: q.map(|v| v as f32),
                    t: t.map(|v| v as f32),
                    rms: 0.05,
                    port_status: 0x31,
                    frame: 100,
                },
            }
        })
        .collect();
    BxReply {
        handles,
        system_status: 0,
    }
    .to_bytes()
    .expect("encodable BX")
}

fn tx(tools: usize) -> Vec<u8> {
    let handles = (0..tools)
        .map(|i| {
            let (q, t) = pose(i);
            TxHandle {
                handle: 0x0A + i as u8,
                data: TxData::Valid {
                    q,
                    t,
                    err: 0.05,
                    port_status: 0x31,
                    frame: 100,
                },
            }
        })
        .collect();
    TxReply {
        handles,
        system_status: 0,
    }
    .to_bytes()
    .expect("encodable TX")
}

#[test]
fn bx_and_tx_through_the_relay_do_not_allocate() {
    let text = include_str!("../../../calib/example-default-seed1.json");
    let calibration = Calibration::from_json(text).expect("the shipped calibration loads");
    let corrector = calibration.corrector();
    // With an expected error set on every corrected tool.
    let expected = emcal_math::field::ExpectedErrorModel {
        coverage: 0.95,
        bounds: *emcal_math::ErrorField::bounds(&calibration.model),
        position_mm: [0.2; 8],
        orientation_deg: [0.05; 8],
    };
    // With the distortion monitor (and its flag) on the path too.
    let threshold = emcal_proxy::monitor::Threshold {
        position_mm: 0.5,
        orientation_deg: 0.25,
    };
    let monitor = emcal_proxy::monitor::MonitorOptions::new(MonitorSpec::Fixed(0x0A), threshold);
    let options = RelayOptions::default()
        .with_monitor(Some(monitor), true)
        .with_expected(Some(expected));
    let mut relay = Relay::new(options, Some(corrector), DEFAULT_BAUD);
    let mut io = NullIo::default();
    let rounds: [(&[u8], Vec<u8>); 3] = [
        (b"BX:080100EC\r", bx(1)),
        (b"BX:080100EC\r", bx(8)),
        (b"TX:0801C19B\r", tx(4)),
    ];
    let round = |relay: &mut Relay, io: &mut NullIo| {
        for (cmd, reply) in &rounds {
            relay.on_client_bytes(cmd, None, io).expect("command");
            relay
                .on_device_bytes(reply, Instant::now(), io)
                .expect("reply");
            relay.on_client_bytes(cmd, None, io).expect("command");
            for b in reply.chunks(1) {
                relay.on_device_bytes(b, Instant::now(), io).expect("byte");
            }
        }
    };
    round(&mut relay, &mut io);

    let before = allocations();
    for _ in 0..200 {
        round(&mut relay, &mut io);
    }
    let during = allocations() - before;
    assert_eq!(during, 0, "the relay allocated {during} times");
    assert_eq!(io.frames, 201 * 6);
    assert_eq!(io.corrected_frames, io.frames);
    let c = relay.stats().correction;
    assert_eq!(c.corrected, 201 * 2 * (1 + 8 + 4), "{c:?}");
}
