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
    let bounds = *emcal_math::ErrorField::bounds(&calibration.model);
    assert_relay_does_not_allocate(calibration.corrector(), bounds);
}

/// The same with an orientation-aware model (`bernstein:2+axis:1`) in the shipped box, fitted on
/// axes within about 30° of the test poses' axis: the correction reads the measured axis.
#[test]
fn an_axis_model_through_the_relay_does_not_allocate() {
    use emcal_math::field::{ErrorField, ErrorSample, FitOptions, ModelSpec, fit_model};
    use emcal_math::{Corrector, SafetyBound};
    use nalgebra::{Point3, UnitQuaternion, Vector3};
    let text = include_str!("../../../calib/example-default-seed1.json");
    let shipped = Calibration::from_json(text).expect("the shipped calibration loads");
    let b = *shipped.model.bounds();
    let (q, _) = pose(0);
    let a0 = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
        * Vector3::z();
    let mut samples = Vec::new();
    for i in 0..1200 {
        let u = |k: usize| ((i * k) % 97) as f64 / 96.0;
        let p = Point3::new(
            b.min[0] + u(13) * (b.max[0] - b.min[0]),
            b.min[1] + u(29) * (b.max[1] - b.min[1]),
            b.min[2] + u(53) * (b.max[2] - b.min[2]),
        );
        let tilt = UnitQuaternion::from_euler_angles(0.5 * (u(7) - 0.5), 0.5 * (u(11) - 0.5), 0.0);
        let a = tilt * a0;
        let e = Vector3::new(0.3 + 0.5 * a.x, -0.2 * a.y, 0.1 * p.x / 100.0 + 0.4 * a.z);
        samples.push(ErrorSample {
            a,
            ..ErrorSample::new(p, e, 1e-3 * e)
        });
    }
    let spec: ModelSpec = "bernstein:2+axis:1".parse().expect("spec");
    let model = fit_model(&spec, &samples, &FitOptions::default()).expect("axis fit");
    assert!(model.axes().is_some_and(|c| c.contains(&a0)));
    assert_relay_does_not_allocate(
        Corrector::new(model, SafetyBound::from_samples(&samples)),
        b,
    );
}

fn assert_relay_does_not_allocate(
    corrector: emcal_math::Corrector,
    bounds: emcal_math::field::Aabb,
) {
    // With an expected error set on every corrected tool.
    let expected = emcal_math::field::ExpectedErrorModel {
        coverage: 0.95,
        bounds,
        position_mm: [0.2; 8],
        orientation_deg: [0.05; 8],
        leverage: None,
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
    let mut bad = rounds[1].1.clone();
    bad[20] ^= 0x01;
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
        // A byte flipped inside a pose (bad CRC: the held bytes go out as they came), and a
        // reply cut short inside a pose (flushed by the next command).
        let (cmd, reply) = &rounds[1];
        relay.on_client_bytes(cmd, None, io).expect("command");
        relay
            .on_device_bytes(&bad, Instant::now(), io)
            .expect("bad reply");
        relay.on_client_bytes(cmd, None, io).expect("command");
        relay
            .on_device_bytes(&reply[..30], Instant::now(), io)
            .expect("cut reply");
    };
    round(&mut relay, &mut io);

    let before = allocations();
    for _ in 0..200 {
        round(&mut relay, &mut io);
    }
    let during = allocations() - before;
    assert_eq!(during, 0, "the relay allocated {during} times");
    assert_eq!(relay.stats().bad_crc_replies, 201);
    assert_eq!(io.frames, 201 * 6);
    assert_eq!(io.corrected_frames, io.frames);
    let c = relay.stats().correction;
    assert_eq!(c.corrected, 201 * 2 * (1 + 8 + 4), "{c:?}");
}
