//! Criterion benchmarks of emcal's hot paths, with seeded inputs and setup outside the timed loop.
//!
//! - `frame/*`: the pieces of what the proxy does per tracking reply (`frame/rewrite` with the
//!   proxy's own correction callback, `emcal_proxy::correct_tool`); it must stay far below the
//!   25 ms frame period and below the serial line's own byte time (one BX byte at 115200 baud is
//!   ~87 µs).
//! - `relay/*`: one reply through `emcal_proxy::Relay` exactly as the proxy feeds it: the command
//!   from the client, then the reply from the device in one read; the wire rewrite with the shipped
//!   calibration, the decode and both log records, into a `RelayIo` that discards (`bx-8`: four
//!   dual-5DOF ports, 8 handles).
//! - `frame/expected/*`: the expected-error bound the relay sets on each corrected tool of the
//!   log record (after the reply's bytes went to the client).
//! - `fit/*`: the offline calibration steps.
//!
//! Run: `cargo bench --bench frame` (full), `cargo test --benches` (smoke: each once).

use std::hint::black_box;
use std::time::Instant;

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use emcal_math::field::moments::BernsteinMoments;
use emcal_math::field::{
    Aabb, AxisModelSpec, ErrorSample, ExpectedErrorModel, FitOptions, Leverage, ModelSpec,
    fit_model,
};
use emcal_math::{
    Corrector, Pose, PosePair, RegistrationOptions, SafetyBound, horn, pose::pose_from_ndi,
    register,
};
use emcal_ndi::codec::bx::{BxHandle, BxReply, HandleData};
use emcal_ndi::codec::tx::{TxData, TxHandle, TxReply};
use emcal_ndi::{PoseRewriter, Reply, RewriteFormat};
use emcal_proxy::relay::DEFAULT_BAUD;
use emcal_proxy::{NullIo, Relay, RelayOptions, Selection, ToolOutcome, correct_tool};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A smooth synthetic error field: a few millimetres and a few tenths of a degree.
fn field(p: &Point3<f64>) -> [f64; 6] {
    let (x, y, z) = (p.x / 100.0, p.y / 100.0, (p.z + 250.0) / 100.0);
    [
        1.5 * x * y + 0.8 * z * z,
        -1.2 * x * x + 0.5 * y * z,
        0.9 * x * z - 0.6 * y,
        0.004 * x * y,
        -0.003 * z,
        0.002 * x * x,
    ]
}

fn samples(n: usize, seed: u64) -> Vec<ErrorSample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let p = Point3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-350.0..-150.0),
            );
            let f = field(&p);
            ErrorSample {
                p,
                e: Vector3::new(f[0], f[1], f[2]),
                r: Vector3::new(f[3], f[4], f[5]),
                a: Vector3::z(),
                w: 1.0,
                axis_only: false,
            }
        })
        .collect()
}

/// [`samples`] with measured axes of [`random_pose`]'s rotations (within 40° of ẑ) and an
/// axis-dependent term `G a` of about a millimetre added, for orientation-aware models.
fn axis_samples(n: usize, seed: u64) -> Vec<ErrorSample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5a);
    samples(n, seed)
        .into_iter()
        .map(|s| {
            let a = random_pose(&mut rng).rotation * Vector3::z();
            let g = Vector3::new(0.6 * a.x - 0.2 * a.z, 0.5 * a.y, 0.4 * a.z + 0.1 * a.x);
            ErrorSample {
                a,
                e: s.e + g,
                r: s.r + 1e-3 * g,
                ..s
            }
        })
        .collect()
}

fn corrector(spec: &str, n: usize) -> Corrector {
    let spec: ModelSpec = spec.parse().expect("valid model spec");
    let s = if spec.uses_axis() {
        axis_samples(n, 7)
    } else {
        samples(n, 7)
    };
    let model = fit_model(&spec, &s, &FitOptions::default()).expect("fit");
    Corrector::new(model, SafetyBound::from_samples(&s))
}

fn random_pose(rng: &mut ChaCha8Rng) -> Pose {
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    let angle = rng.random_range(-0.7..0.7);
    Pose::from_parts(
        Translation3::new(
            rng.random_range(-90.0..90.0),
            rng.random_range(-90.0..90.0),
            rng.random_range(-340.0..-160.0),
        ),
        UnitQuaternion::from_scaled_axis(axis.normalize() * angle),
    )
}

fn bx_reply(tools: usize) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let handles = (0..tools)
        .map(|i| {
            let (q, t) = emcal_math::pose::pose_to_ndi(&random_pose(&mut rng));
            BxHandle {
                handle: 0x0A + i as u8,
                data: HandleData::Valid {
                    q: q.map(|v| v as f32),
                    t: t.map(|v| v as f32),
                    rms: 0.05,
                    port_status: 0x31,
                    frame: 1000 + i as u32,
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

fn tx_reply(tools: usize) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let handles = (0..tools)
        .map(|i| {
            let (q, t) = emcal_math::pose::pose_to_ndi(&random_pose(&mut rng));
            let (q, t) = emcal_ndi::codec::tx::quantize_pose(q, t);
            TxHandle {
                handle: 0x0A + i as u8,
                data: TxData::Valid {
                    q,
                    t,
                    err: 0.05,
                    port_status: 0x31,
                    frame: 1000 + i as u32,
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

fn bench_correct(c: &mut Criterion) {
    let mut g = c.benchmark_group("frame/correct");
    g.throughput(Throughput::Elements(1));
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let poses: Vec<Pose> = (0..256).map(|_| random_pose(&mut rng)).collect();
    for (name, spec) in [
        ("bernstein-deg3", "bernstein:3"),
        ("bernstein-deg4", "bernstein:4"),
        ("bernstein-deg8", "bernstein:8"),
        ("kdtree", "kdtree"),
        ("bernstein-deg4-axis2", "bernstein:4+axis:2"),
    ] {
        let corr = corrector(spec, 3000);
        // The timed poses are corrected (not passed raw early), axis models included.
        let corrected = poses
            .iter()
            .filter(|p| corr.correct(p).1 == emcal_math::correction::Outcome::Corrected)
            .count();
        assert!(
            corrected * 10 >= poses.len() * 9,
            "{name}: {corrected} corrected"
        );
        let mut i = 0usize;
        g.bench_function(name, |b| {
            b.iter(|| {
                i = (i + 1) % poses.len();
                let (q, t) = emcal_math::pose::pose_to_ndi(&poses[i]);
                black_box(corr.correct_ndi(black_box(q), black_box(t)))
            })
        });
    }
    g.finish();
}

fn bench_rewrite(c: &mut Criterion) {
    let mut g = c.benchmark_group("frame/rewrite");
    let corr = corrector("bernstein:4", 3000);
    let all = Selection::default();
    for (name, format, bytes) in [
        ("bx-1tool", RewriteFormat::Bx, bx_reply(1)),
        ("bx-4tools", RewriteFormat::Bx, bx_reply(4)),
        ("bx-8tools", RewriteFormat::Bx, bx_reply(8)),
        ("tx-1tool", RewriteFormat::Tx, tx_reply(1)),
        ("tx-4tools", RewriteFormat::Tx, tx_reply(4)),
    ] {
        g.throughput(Throughput::Bytes(bytes.len() as u64));
        let mut rw = PoseRewriter::new();
        let mut out = vec![0u8; bytes.len() + 256];
        g.bench_function(name, |b| {
            b.iter(|| {
                rw.start(format);
                let mut fix = |h: u8, ind: f64, q: &mut [f64; 4], t: &mut [f64; 3]| {
                    correct_tool(&corr, &all, h, ind, q, t) == ToolOutcome::Corrected
                };
                let n = rw
                    .push(black_box(&bytes), &mut out, &mut fix)
                    .expect("room");
                let m = rw.flush(&mut out[n..]).expect("room");
                black_box(n + m)
            })
        });
        // The same bytes arriving one at a time, as from a slow serial port.
        let mut rw = PoseRewriter::new();
        g.bench_function(format!("{name}-bytewise"), |b| {
            b.iter(|| {
                rw.start(format);
                let mut fix = |h: u8, ind: f64, q: &mut [f64; 4], t: &mut [f64; 3]| {
                    correct_tool(&corr, &all, h, ind, q, t) == ToolOutcome::Corrected
                };
                let mut n = 0;
                for byte in bytes.chunks(1) {
                    n += rw.push(byte, &mut out[n..], &mut fix).expect("room");
                }
                black_box(n)
            })
        });
    }
    g.finish();
}

fn bench_decode(c: &mut Criterion) {
    let mut g = c.benchmark_group("frame/decode");
    let bx = bx_reply(4);
    let tx = tx_reply(4);
    g.throughput(Throughput::Bytes(bx.len() as u64));
    g.bench_function("bx-4tools", |b| {
        b.iter(|| black_box(BxReply::decode(black_box(&bx))))
    });
    g.throughput(Throughput::Bytes(tx.len() as u64));
    g.bench_function("tx-4tools", |b| {
        b.iter(|| black_box(TxReply::decode(black_box(&tx))))
    });
    g.finish();
}

fn bench_relay(c: &mut Criterion) {
    let mut g = c.benchmark_group("relay");
    let text = include_str!("../calib/example-default-seed1.json");
    let corrector = emcal_math::Calibration::from_json(text)
        .expect("the shipped calibration loads")
        .corrector();
    for (name, cmd, reply) in [
        ("bx-1", &b"BX:080100EC\r"[..], bx_reply(1)),
        ("bx-8", &b"BX:080100EC\r"[..], bx_reply(8)),
        ("tx-4", &b"TX:0801C19B\r"[..], tx_reply(4)),
    ] {
        let mut relay = Relay::new(
            RelayOptions::default(),
            Some(corrector.clone()),
            DEFAULT_BAUD,
        );
        let mut io = NullIo::default();
        g.throughput(Throughput::Bytes(reply.len() as u64));
        g.bench_function(name, |b| {
            b.iter(|| {
                relay
                    .on_client_bytes(black_box(cmd), None, &mut io)
                    .expect("command");
                relay
                    .on_device_bytes(black_box(&reply), Instant::now(), &mut io)
                    .expect("reply");
            })
        });
        // Only when the benchmark ran (a filter on the command line may skip it).
        assert_eq!(io.corrected_frames, io.frames, "{name}: every reply logged");
        if io.frames > 0 {
            assert!(relay.stats().correction.corrected > 0, "{name}: corrected");
        }
    }
    g.finish();
}

fn unit_pose(q: [f64; 4], t: [f64; 3]) -> Pose {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    pose_from_ndi(q.map(|v| v / n), t).expect("finite pose")
}

fn registration_pairs(n: usize) -> Vec<PosePair> {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let f_a = unit_pose([0.9, 0.1, -0.3, 0.2], [300.0, -50.0, 1200.0]);
    let f_b = unit_pose([0.95, 0.2, 0.1, -0.1], [10.0, 25.0, -40.0]);
    (0..n)
        .map(|_| {
            let em = random_pose(&mut rng);
            let reference = f_a * em * f_b.inverse();
            PosePair { em, reference }
        })
        .collect()
}

fn bench_fit(c: &mut Criterion) {
    let mut g = c.benchmark_group("fit");
    g.sample_size(10);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let src: Vec<Point3<f64>> = (0..1000)
        .map(|_| {
            Point3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
            )
        })
        .collect();
    let f = random_pose(&mut rng);
    let dst: Vec<Point3<f64>> = src.iter().map(|p| f * p).collect();
    g.bench_function("horn/1000pts", |b| {
        b.iter(|| black_box(horn(black_box(&src), black_box(&dst), None)))
    });
    let pairs = registration_pairs(300);
    let opts = RegistrationOptions::default();
    g.bench_function("registration/300poses", |b| {
        b.iter(|| black_box(register(black_box(&pairs), &opts)))
    });
    let s = samples(3000, 9);
    for (name, spec) in [
        ("bernstein-deg4/3000pts", "bernstein:4"),
        ("bernstein-deg8/3000pts", "bernstein:8"),
        ("kdtree/3000pts", "kdtree"),
    ] {
        let spec: ModelSpec = spec.parse().expect("spec");
        g.bench_function(name, |b| {
            b.iter_batched(
                || s.clone(),
                |s| black_box(fit_model(&spec, &s, &FitOptions::default())),
                BatchSize::LargeInput,
            )
        });
    }
    // The same fits from one pass of weighted moments (`emcal_math::field::moments`).
    let bounds = Aabb::from_points(s.iter().map(|x| &x.p)).expect("box");
    for degree in [4, 8] {
        g.bench_function(format!("bernstein-deg{degree}-moments/3000pts"), |b| {
            b.iter(|| {
                let m =
                    BernsteinMoments::accumulate(degree, &bounds, black_box(&s)).expect("moments");
                black_box(m.fit(degree, &FitOptions::default()))
            })
        });
    }
    g.finish();
}

/// The expected-error bound the relay sets on each corrected tool after the reply went on to the
/// client (`emcal_proxy::expected::annotate` → `ExpectedErrorModel::eval_pose_at`): a
/// position-only model's trilinear corners, and an orientation-aware model's corners widened by
/// its leverage `√(1 + h)` (one forward solve with the packed Cholesky factor).
fn bench_expected(c: &mut Criterion) {
    let mut g = c.benchmark_group("frame/expected");
    g.throughput(Throughput::Elements(1));
    let s = axis_samples(3000, 7);
    let bounds = Aabb {
        min: [-100.0, -100.0, -350.0],
        max: [100.0, 100.0, -150.0],
    };
    let positions: Vec<Point3<f64>> = s.iter().map(|x| x.p).collect();
    let axes: Vec<Vector3<f64>> = s.iter().map(|x| x.a).collect();
    let pos_mm: Vec<f64> = (0..s.len())
        .map(|i| 0.1 + 0.001 * (i % 97) as f64)
        .collect();
    let rot_deg: Vec<f64> = pos_mm.iter().map(|p| 0.3 * p).collect();
    let spec = AxisModelSpec {
        degree: 4,
        axis_degree: 2,
    };
    let leverage = Leverage::of_fit(spec, &s, &FitOptions::default()).expect("leverage");
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let poses: Vec<([f64; 4], [f64; 3])> = (0..256)
        .map(|_| emcal_math::pose::pose_to_ndi(&random_pose(&mut rng)))
        .collect();
    for (name, leverage) in [
        ("position-only", None),
        ("bernstein-deg4-axis2", Some(leverage)),
    ] {
        let model = ExpectedErrorModel::fit_with_leverage(
            &bounds, &positions, &axes, &pos_mm, &rot_deg, 0.95, leverage,
        )
        .expect("expected-error model");
        let mut i = 0usize;
        g.bench_function(name, |b| {
            b.iter(|| {
                i = (i + 1) % poses.len();
                let (q, t) = poses[i];
                black_box(model.eval_pose_at(black_box(t), black_box(q)))
            })
        });
    }
    g.finish();
}

criterion_group!(
    benches,
    bench_correct,
    bench_expected,
    bench_rewrite,
    bench_decode,
    bench_relay,
    bench_fit
);
criterion_main!(benches);
