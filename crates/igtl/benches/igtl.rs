//! Criterion benchmarks of what a tracking server does per frame and tool: build a TRANSFORM from
//! a pose, encode it (header version 1 and 2), and decode a client's message.
//!
//! Run: `cargo bench -p emcal-igtl` (full), `cargo test -p emcal-igtl --benches` (smoke: each once).

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use emcal_igtl::{
    Decoder, DeviceName, Envelope, MetaEntry, TRANSFORM_MESSAGE_LEN, Timestamp, Transform, crc64,
    encode, encode_to_vec,
};

fn bench(c: &mut Criterion) {
    let name = DeviceName::new("Sensor0AToTracker").expect("name");
    let stamp = Timestamp::from_unix_nanos(1_766_000_000_123_456_789).expect("time");
    let q = [0.9, 0.1, -0.3, 0.2];
    let t = [12.5, -3.25, -250.0];
    let pose = Transform::from_quaternion(q, t).expect("pose");
    let meta = [MetaEntry::text("TransformStatus", "OK")];

    let mut g = c.benchmark_group("igtl");
    g.throughput(Throughput::Elements(1));
    g.bench_function("transform-from-quaternion", |b| {
        b.iter(|| Transform::from_quaternion(black_box(q), black_box(t)))
    });
    g.bench_function("encode-transform-v1", |b| {
        let mut wire = [0u8; TRANSFORM_MESSAGE_LEN];
        let env = Envelope::v1(name, stamp);
        b.iter(|| encode(&mut wire, black_box(&env), black_box(&pose)))
    });
    g.bench_function("encode-transform-v2-metadata", |b| {
        let mut wire = [0u8; 256];
        let env = Envelope::v2(name, stamp).with_metadata(&meta);
        b.iter(|| encode(&mut wire, black_box(&env), black_box(&pose)))
    });
    g.bench_function("crc64-48B", |b| {
        let body = pose.to_bytes();
        b.iter(|| crc64(black_box(&body)))
    });
    g.bench_function("decode-transform-v1", |b| {
        let wire = encode_to_vec(&Envelope::v1(name, stamp), &pose).expect("encode");
        let mut decoder = Decoder::new();
        b.iter(|| {
            decoder.push(black_box(&wire));
            let m = decoder.next_message().expect("valid").expect("complete");
            black_box(m.body().expect("transform"));
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
