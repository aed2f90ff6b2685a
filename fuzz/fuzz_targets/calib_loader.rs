//! The calibration loader (`emcal_calib::calibfile::load_text`, the checks `emcal proxy` and
//! `emcal correct` run on a file): no panic on any text; a text it accepts writes back
//! (`to_text`) to a text it accepts again with the same calibration, and its corrector corrects a
//! pose inside and one outside the box without panicking, every output finite.
#![no_main]

use std::path::Path;

use emcal_calib::calibfile;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = Path::new("fuzz.json");
    let Ok(calibration) = calibfile::load_text(path, text) else {
        return;
    };
    let again = calibfile::to_text(&calibration).expect("an accepted calibration writes");
    let reloaded = calibfile::load_text(path, &again).expect("its text loads again");
    assert_eq!(calibfile::to_text(&reloaded).expect("writes"), again);
    for clamp in [false, true] {
        let corrector = calibfile::corrector(&calibration, clamp);
        for t in [[0.0f64, 0.0, -150.0], [10.0, -20.0, -200.0], [1e6, 0.0, 0.0]] {
            let (q, t, _) = corrector.correct_ndi([1.0, 0.0, 0.0, 0.0], t);
            assert!(q.iter().chain(t.iter()).all(|v| v.is_finite()), "{q:?} {t:?}");
        }
    }
});
