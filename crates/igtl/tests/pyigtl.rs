//! Interoperability with pyigtl, an OpenIGTLink implementation written apart from emcal.
//!
//! (a) Messages our encoder wrote are read by pyigtl (`tests/python/igtl_pyigtl.py decode`),
//! which prints what it found and checks each CRC with its own CRC-64; (b) messages pyigtl wrote
//! (`encode`) are read by our decoder, fed in small chunks. Header versions 1 and 2 (with
//! metadata and message ids), TRANSFORM, STATUS, CAPABILITY, GET_CAPABIL, GET_STATUS, STRING.
//!
//! Needs Python with pyigtl (pinned in `.ci/requirements.txt`): `EMCAL_PYTHON` (set by
//! `.ci/test`), else the repository's `.venv`. The test fails, never skips, when neither has it:
//! `EMCAL_PYTHON=$(bash .ci/python-env) cargo test -p emcal-igtl --test pyigtl -- --nocapture`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use emcal_igtl::{
    Body, Capability, Decoder, DeviceName, Empty, Envelope, HeaderVersion, MetaEntry, Name, Status,
    StatusCode, Timestamp, Transform, TypeName, encode_to_vec,
};
use serde_json::{Value, json};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The interpreter with pyigtl; panics with the fix when there is none.
fn python() -> PathBuf {
    let fix = "run `bash .ci/python-env` (it creates .venv with the pinned pyigtl and prints its \
               interpreter), then `export EMCAL_PYTHON=$(bash .ci/python-env)`; or run the whole \
               suite with `bash .ci/test`";
    let candidate = match std::env::var_os("EMCAL_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => {
            let venv = repo_root().join(".venv/bin/python");
            assert!(
                venv.exists(),
                "EMCAL_PYTHON is not set and {} does not exist: {fix}",
                venv.display()
            );
            venv
        }
    };
    let check = Command::new(&candidate)
        .args(["-c", "import pyigtl; print(pyigtl.__version__)"])
        .output();
    match check {
        Ok(out) if out.status.success() => candidate,
        Ok(out) => panic!(
            "{} cannot import pyigtl ({}): {fix}",
            candidate.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(e) => panic!("cannot run {}: {e}: {fix}", candidate.display()),
    }
}

/// Runs the script with `args`; its stdout as one JSON value per line.
fn run_script(args: &[&Path]) -> Vec<Value> {
    let script = repo_root().join("tests/python/igtl_pyigtl.py");
    let out = Command::new(python())
        .arg(&script)
        .args(args)
        .output()
        .expect("run igtl_pyigtl.py");
    assert!(
        out.status.success(),
        "igtl_pyigtl.py {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect()
}

/// A small deterministic generator (xorshift64*), so that failures reproduce.
struct Gen(u64);

impl Gen {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    fn pose(&mut self) -> Transform {
        let q = [self.unit(), self.unit(), self.unit(), self.unit()];
        let t = [
            self.unit() * 300.0,
            self.unit() * 300.0,
            self.unit() * 500.0,
        ];
        Transform::from_quaternion(q, t).expect("non-zero quaternion")
    }
}

/// Around now (2026), 40 Hz apart, with arbitrary nanoseconds.
fn log_time(i: u64, g: &mut Gen) -> u64 {
    1_766_000_000_000_000_000 + i * 25_000_000 + g.next() % 1_000_000_000
}

fn name(s: &str) -> DeviceName {
    DeviceName::new(s).expect("device name")
}

/// What we wrote, to compare with what pyigtl read.
struct Written {
    bytes: Vec<u8>,
    version: u16,
    device: String,
    type_name: &'static str,
    log_time: u64,
    message_id: u32,
    metadata: BTreeMap<String, String>,
    check: Value,
}

fn our_messages() -> Vec<Written> {
    let mut g = Gen(0x1234_5678_9ABC_DEF1);
    let meta_text = [("TransformStatus", "OK"), ("Unité", "mm ✓")];
    let meta: Vec<MetaEntry<'_>> = meta_text
        .iter()
        .map(|(k, v)| MetaEntry::text(k, v))
        .collect();
    let mut out = Vec::new();
    let mut push = |env: Envelope<'_>, type_name, bytes: Vec<u8>, log_time, check| {
        out.push(Written {
            bytes,
            version: env.version.number(),
            device: env.device_name.as_str().to_owned(),
            type_name,
            log_time,
            message_id: env.message_id,
            metadata: env
                .metadata
                .iter()
                .map(|e| (e.key.to_owned(), e.value_str().unwrap_or("?").to_owned()))
                .collect(),
            check,
        })
    };
    for i in 0..60u64 {
        let t = log_time(i, &mut g);
        let pose = g.pose();
        let device = match i % 3 {
            0 => "Sensor0AToTracker".to_owned(),
            1 => "Sensor0ARawToTracker".to_owned(),
            _ => format!("Sensor{:02X}ToTracker", i),
        };
        let stamp = Timestamp::from_unix_nanos(t).unwrap();
        let env = if i % 4 == 3 {
            Envelope::v2(name(&device), stamp)
                .with_message_id(i as u32)
                .with_metadata(&meta)
        } else {
            Envelope::v1(name(&device), stamp)
        };
        let m = pose.matrix4();
        push(
            env,
            "TRANSFORM",
            encode_to_vec(&env, &pose).unwrap(),
            t,
            json!(m),
        );
    }
    let t = log_time(100, &mut g);
    let stamp = Timestamp::from_unix_nanos(t).unwrap();
    let status = Status {
        code: StatusCode::NOT_READY,
        subcode: -5,
        error_name: Name::new("NotReady").unwrap(),
        message: "tool 0B missing ✓",
    };
    let status_check = json!({"code": 13, "subcode": -5, "error_name": "NotReady", "message": "tool 0B missing ✓"});
    for env in [
        Envelope::v1(name("Tracker"), stamp),
        Envelope::v2(name("Tracker"), stamp).with_message_id(7),
    ] {
        push(
            env,
            "STATUS",
            encode_to_vec(&env, &status).unwrap(),
            t,
            status_check.clone(),
        );
    }
    let types =
        ["TRANSFORM", "STATUS", "GET_CAPABIL", "CAPABILITY"].map(|n| TypeName::new(n).unwrap());
    let env = Envelope::v1(name("emcal"), stamp);
    push(
        env,
        "CAPABILITY",
        encode_to_vec(&env, &Capability::new(&types)).unwrap(),
        t,
        json!(["TRANSFORM", "STATUS", "GET_CAPABIL", "CAPABILITY"]),
    );
    for (q, type_name) in [
        (Empty::get_capability(), "GET_CAPABIL"),
        (Empty::get_status(), "GET_STATUS"),
    ] {
        let env = Envelope::v2(name(""), Timestamp::ZERO);
        push(
            env,
            type_name,
            encode_to_vec(&env, &q).unwrap(),
            0,
            Value::Null,
        );
    }
    out
}

#[test]
fn pyigtl_reads_what_we_write() {
    let written = our_messages();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ours.bin");
    let stream: Vec<u8> = written.iter().flat_map(|w| w.bytes.clone()).collect();
    std::fs::write(&path, &stream).unwrap();
    let read = run_script(&[Path::new("decode"), &path]);
    assert_eq!(read.len(), written.len());
    let mut worst_fraction_ns: i64 = 0;
    for (w, r) in written.iter().zip(&read) {
        let what = format!("{} {}", w.type_name, w.device);
        assert_eq!(r["type"], w.type_name, "{what}");
        assert_eq!(r["device"], w.device.as_str(), "{what}");
        assert_eq!(r["header_version"], w.version, "{what}");
        assert_eq!(r["message_id"], w.message_id, "{what}");
        assert_eq!(r["crc_ok"], true, "{what}: pyigtl's CRC-64 disagrees");
        assert_eq!(
            r["body_size"].as_u64(),
            Some(w.bytes.len() as u64 - 58),
            "{what}"
        );
        let meta: BTreeMap<String, String> = serde_json::from_value(r["metadata"].clone()).unwrap();
        assert_eq!(meta, w.metadata, "{what}");
        // pyigtl's timestamp: float seconds, and the reference fraction -> nanoseconds conversion.
        let secs = r["timestamp"].as_f64().unwrap();
        assert!(
            (secs - w.log_time as f64 / 1e9).abs() < 1e-6,
            "{what}: {secs}"
        );
        assert_eq!(
            r["seconds"].as_u64(),
            Some(w.log_time / 1_000_000_000),
            "{what}"
        );
        let theirs = r["fraction_ns"].as_i64().unwrap();
        let ours = (w.log_time % 1_000_000_000) as i64;
        worst_fraction_ns = worst_fraction_ns.max((theirs - ours).abs());
        match w.type_name {
            "TRANSFORM" => {
                // pyigtl prints each float32 as the double it equals; serde_json reads doubles to
                // within an ulp, which rounds back to the same float32.
                let theirs: Vec<Vec<f64>> = serde_json::from_value(r["matrix"].clone()).unwrap();
                let theirs: Vec<Vec<f32>> = theirs
                    .iter()
                    .map(|row| row.iter().map(|&v| v as f32).collect())
                    .collect();
                let ours: Vec<Vec<f32>> = serde_json::from_value(w.check.clone()).unwrap();
                assert_eq!(theirs, ours, "{what}");
            }
            "STATUS" => {
                for key in ["code", "subcode", "error_name", "message"] {
                    assert_eq!(r[key], w.check[key], "{what}: {key}");
                }
            }
            "CAPABILITY" => assert_eq!(r["types"], w.check, "{what}"),
            _ => {}
        }
    }
    println!(
        "pyigtl read {} messages of ours; its fraction->ns differs from ours by at most {worst_fraction_ns} ns",
        read.len()
    );
    // The reference library's bitwise fraction -> ns conversion (which pyigtl copies) is off the
    // exact value by up to 10 ns (measured over 200 000 random fractions).
    assert!(worst_fraction_ns <= 12, "{worst_fraction_ns} ns");
}

#[test]
fn we_read_what_pyigtl_writes() {
    let mut g = Gen(0x0F1E_2D3C_4B5A_6978);
    let mut specs = Vec::new();
    for i in 0..60u64 {
        let m = g.pose().matrix4().map(|row| row.map(f64::from));
        let v2 = i % 3 == 2;
        let mut s = json!({
            "type": "TRANSFORM",
            "device": format!("Sensor{:02X}ToTracker", i % 20),
            "timestamp_ns": log_time(i, &mut g),
            "header_version": if v2 { 2 } else { 1 },
            "matrix": m,
        });
        if v2 {
            s["message_id"] = json!(1000 + i);
            s["metadata"] = json!({"TransformStatus": "OK", "Frame": format!("{i}")});
        }
        specs.push(s);
    }
    let t = log_time(200, &mut g);
    specs.push(json!({"type": "STRING", "device": "Text", "timestamp_ns": t, "header_version": 1, "string": "hello Slicer"}));
    for v in [1, 2] {
        specs.push(
            json!({"type": "STATUS", "device": "Tracker", "timestamp_ns": t, "header_version": v,
            "code": 1, "subcode": 12345678901i64, "error_name": "OK", "message": "all tools seen"}),
        );
    }
    specs.push(
        json!({"type": "CAPABILITY", "device": "Slicer", "timestamp_ns": t, "header_version": 1,
        "types": ["TRANSFORM", "STATUS", "STRING"]}),
    );
    specs
        .push(json!({"type": "GET_CAPABIL", "device": "", "timestamp_ns": 0, "header_version": 2}));
    let dir = tempfile::tempdir().unwrap();
    let spec_path = dir.path().join("spec.json");
    let out_path = dir.path().join("pyigtl.bin");
    std::fs::write(&spec_path, serde_json::to_vec(&specs).unwrap()).unwrap();
    let written = run_script(&[Path::new("encode"), &spec_path, &out_path]);
    let stream = std::fs::read(&out_path).unwrap();
    assert_eq!(written.len(), specs.len());

    let mut decoder = Decoder::new();
    let mut seen = 0;
    let mut worst_fraction_units: i64 = 0;
    for chunk in stream.chunks(7) {
        decoder.push(chunk);
        while let Some(m) = decoder.next_message().expect("pyigtl's message decodes") {
            let (s, w) = (&specs[seen], &written[seen]);
            let what = format!("#{seen} {}", s["type"]);
            assert_eq!(
                m.header.type_name.as_str(),
                s["type"].as_str().unwrap(),
                "{what}"
            );
            assert_eq!(
                m.header.device_name.as_str(),
                s["device"].as_str().unwrap(),
                "{what}"
            );
            let want_version = if s["header_version"] == 2 {
                HeaderVersion::V2
            } else {
                HeaderVersion::V1
            };
            assert_eq!(m.header.version, want_version, "{what}");
            assert_eq!(m.header.crc, w["crc"].as_u64().unwrap(), "{what}");
            assert_eq!(
                u64::from(m.message_id()),
                s["message_id"].as_u64().unwrap_or(0),
                "{what}"
            );
            let meta: BTreeMap<String, String> = m
                .metadata
                .iter()
                .map(|e| (e.key.to_owned(), e.value_str().unwrap().to_owned()))
                .collect();
            let want_meta: BTreeMap<String, String> =
                serde_json::from_value(s.get("metadata").cloned().unwrap_or(json!({}))).unwrap();
            assert_eq!(meta, want_meta, "{what}");
            // Timestamps: the raw fields pyigtl wrote, and the two fraction conversions.
            let ns = s["timestamp_ns"].as_u64().unwrap();
            assert_eq!(
                u64::from(m.header.timestamp.seconds()),
                w["seconds"].as_u64().unwrap(),
                "{what}"
            );
            assert_eq!(
                u64::from(m.header.timestamp.fraction()),
                w["fraction"].as_u64().unwrap(),
                "{what}"
            );
            assert!(
                m.header.timestamp.unix_nanos().abs_diff(ns) < 1_000,
                "{what}: float seconds"
            );
            let ours = i64::from(Timestamp::from_unix_nanos(ns).unwrap().fraction());
            let theirs = w["fraction_of_ns"].as_i64().unwrap();
            worst_fraction_units = worst_fraction_units.max((ours - theirs).abs());
            match (s["type"].as_str().unwrap(), m.body().expect("body decodes")) {
                ("TRANSFORM", Body::Transform(t)) => {
                    let want: Vec<Vec<f32>> =
                        serde_json::from_value::<Vec<Vec<f64>>>(s["matrix"].clone())
                            .unwrap()
                            .iter()
                            .map(|row| row.iter().map(|&v| v as f32).collect())
                            .collect();
                    let got: Vec<Vec<f32>> = t.matrix4().iter().map(|r| r.to_vec()).collect();
                    assert_eq!(got, want, "{what}");
                }
                ("STATUS", Body::Status(st)) => {
                    assert_eq!(st.code, StatusCode::OK);
                    assert_eq!(st.subcode, 12_345_678_901);
                    assert_eq!(st.error_name, "OK");
                    assert_eq!(st.message, "all tools seen");
                }
                ("CAPABILITY", Body::Capability(c)) => {
                    let names: Vec<String> = c.types().map(|t| t.as_str().to_owned()).collect();
                    assert_eq!(names, ["TRANSFORM", "STATUS", "STRING"]);
                }
                ("GET_CAPABIL", Body::GetCapability) => {}
                ("STRING", Body::Other(raw)) => {
                    // STRING: encoding u16 (3 = US-ASCII), length u16, bytes.
                    assert_eq!(&raw.content[..4], &[0, 3, 0, 12]);
                    assert_eq!(&raw.content[4..], b"hello Slicer");
                }
                (kind, body) => panic!("{what}: {kind} decoded as {body:?}"),
            }
            seen += 1;
        }
    }
    decoder.finish().expect("nothing left over");
    assert_eq!(seen, specs.len());
    println!(
        "we read {seen} messages pyigtl wrote; its ns->fraction differs from ours by at most {worst_fraction_units} units of 2^-32 s"
    );
    // The reference ns -> fraction conversion is off the exact value by up to 36 units (8.4 ns;
    // measured over 200 000 random nanoseconds).
    assert!(worst_fraction_units <= 40, "{worst_fraction_units}");
}
