//! `scikit-surgerynditracker` (unmodified) against `emcal sim`: two 6DOF tools and a dual-5DOF
//! port, two sessions in a row. The library never sends `COMM 00000`, so the second session finds
//! the device at 115200 and must go through the reset path (probe fails at 9600, break, RESETBE6F).

use crate::sim_ndicapi::SCENARIO;
use crate::util::{python, run_client, start_sim, u64s};

#[test]
fn sksurgery_connects_twice_and_tracks_every_handle() {
    python();
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = start_sim(dir.path(), Some(SCENARIO), &[]);

    let (report, stderr) = run_client(
        sim,
        "sksurgery_client.py",
        &[link.as_os_str(), "20".as_ref()],
    );
    assert!(
        stderr.contains("client break inferred"),
        "the second session must have gone through the reset path; sim stderr:\n{stderr}"
    );
    let sessions = report["sessions"].as_array().expect("sessions");
    assert_eq!(sessions.len(), 2);
    for (i, s) in sessions.iter().enumerate() {
        let handles = u64s(&s["handles"]);
        assert_eq!(
            handles,
            vec![0x0A, 0x0B, 0x0C, 0x0D],
            "session {i}: 2 × 6DOF + dual-5DOF"
        );
        let frames = s["frames"].as_array().expect("frames");
        assert_eq!(frames.len(), 20, "session {i}");
        let mut last_frame = 0u64;
        for f in frames {
            let ph = u64s(&f["port_handles"]);
            assert_eq!(ph, handles, "session {i}: every handle in every frame");
            for row in f["tracking"].as_array().expect("tracking") {
                let v: Vec<f64> = row
                    .as_array()
                    .expect("row")
                    .iter()
                    .map(|x| x.as_f64().expect("tracked tools have finite values"))
                    .collect();
                assert_eq!(v.len(), 7, "session {i}: quaternion + position");
                let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]).sqrt();
                assert!(
                    (norm - 1.0).abs() < 2e-4,
                    "unit quaternion, got norm {norm}"
                );
                // Inside the Aurora's volume, in front of the field generator.
                assert!(v[6] < -50.0 && v[6] > -550.0, "z = {}", v[6]);
            }
            let fnums = u64s(&f["frame_numbers"]);
            assert!(
                fnums.iter().all(|&n| n == fnums[0]),
                "one frame number per reply"
            );
            assert!(fnums[0] >= last_frame, "frame numbers advance");
            last_frame = fnums[0];
            for q in f["quality"].as_array().expect("quality") {
                assert!(q.as_f64().is_some(), "quality present");
            }
        }
        // 20 frames polled ~25 ms apart span several device frames.
        let first = frames[0]["frame_numbers"][0].as_u64().expect("n");
        assert!(
            last_frame > first + 5,
            "session {i}: frames {first}..{last_frame}"
        );
    }
}
