//! The per-frame path allocates nothing: encoding TRANSFORM messages into a stack buffer, and
//! decoding a steady stream once the decoder's buffer has grown (a counting global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use emcal_igtl::{
    Body, Decoder, DeviceName, Envelope, MetaEntry, TRANSFORM_MESSAGE_LEN, Timestamp, Transform,
    encode,
};

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; only counts, per thread, on the side.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn per_frame_path_allocates_nothing() {
    // The counter sees this thread's allocations.
    let before = allocations();
    drop(std::hint::black_box(vec![1u8; 8]));
    assert_eq!(allocations() - before, 1);

    let names = ["Sensor0AToTracker", "Sensor0ARawToTracker"].map(|n| DeviceName::new(n).unwrap());
    let meta = [MetaEntry::text("TransformStatus", "OK")];
    let mut decoder = Decoder::new();
    let mut wire = [0u8; 256];
    let mut frame = |i: u64, decoder: &mut Decoder| {
        let pose = Transform::from_quaternion([1.0, 0.1, 0.2, 0.3], [i as f64, 2.0, 3.0]).unwrap();
        let stamp = Timestamp::from_unix_nanos(1_766_000_000_000_000_000 + i * 25_000_000).unwrap();
        for name in names {
            let v1 = Envelope::v1(name, stamp);
            let n = encode(&mut wire, &v1, &pose).unwrap();
            assert_eq!(n, TRANSFORM_MESSAGE_LEN);
            decoder.push(&wire[..n]);
            let v2 = Envelope::v2(name, stamp)
                .with_message_id(i as u32)
                .with_metadata(&meta);
            let n = encode(&mut wire, &v2, &pose).unwrap();
            decoder.push(&wire[..n]);
            let mut seen = 0;
            while let Some(m) = decoder.next_message().unwrap() {
                assert_eq!(m.body().unwrap(), Body::Transform(pose));
                seen += 1;
            }
            assert_eq!(seen, 2);
        }
    };
    // Warm-up: the decoder's buffer grows to its working size.
    for i in 0..4 {
        frame(i, &mut decoder);
    }
    let before = allocations();
    for i in 4..1004 {
        frame(i, &mut decoder);
    }
    assert_eq!(
        allocations() - before,
        0,
        "allocations on the per-frame path"
    );
}
