//! The expected error on `/aurora/corrected`: each corrected tool of a corrected record gains the
//! calibration's 95 % bound at its measured position (and axis) ([`ExpectedErrorModel`]). The proxy and
//! offline `emcal correct` both call [`annotate`] on the record [`crate::policy::mark_record`]
//! built, so the two agree bit for bit. Allocation-free.

use emcal_log::{ExpectedError, FrameRecord};
use emcal_math::field::ExpectedErrorModel;

/// Sets `expected_error` on every corrected tool of `corrected`, evaluated at the measured
/// position of the same tool in `raw` (the record `corrected` was built from: the same tools in
/// the same order). Tools not corrected are left without one.
pub fn annotate(raw: &FrameRecord, corrected: &mut FrameRecord, model: &ExpectedErrorModel) {
    for (tool, measured) in corrected.tools_mut().iter_mut().zip(raw.tools()) {
        if tool.corrected == Some(true) && tool.handle == measured.handle {
            // At the measured position and sensor axis (`R · ẑ`: an orientation-aware model's
            // leverage widens the bound where the calibration had no such pose).
            let x = model.eval_pose_at(measured.t, measured.q);
            tool.expected_error = Some(ExpectedError {
                pos_mm: x.position_mm,
                rot_deg: x.orientation_deg,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_log::{Reason, ToolSample};
    use emcal_math::field::Aabb;

    #[test]
    fn only_corrected_tools_gain_the_bound_at_their_measured_position() {
        let model = ExpectedErrorModel {
            coverage: 0.95,
            bounds: Aabb {
                min: [0.0; 3],
                max: [100.0; 3],
            },
            // 0.2 mm at x = 0, 0.6 mm at x = 100; 0.1 degrees everywhere.
            position_mm: [0.2, 0.6, 0.2, 0.6, 0.2, 0.6, 0.2, 0.6],
            orientation_deg: [0.1; 8],
            leverage: None,
        };
        let q = [1.0, 0.0, 0.0, 0.0];
        let mut raw = FrameRecord::new(5);
        raw.push(ToolSample::ok(0x0A, q, [25.0, 50.0, 50.0], 0.1, 0, 1))
            .unwrap();
        raw.push(ToolSample::ok(0x0B, q, [500.0, 0.0, 0.0], 0.1, 0, 1))
            .unwrap();
        let mut corrected = raw;
        let tools = corrected.tools_mut();
        tools[0] = tools[0].with_correction(true, None);
        tools[0].t = [26.0, 50.0, 50.0];
        tools[1] = tools[1].with_correction(false, Some(Reason::OutsideBox));
        annotate(&raw, &mut corrected, &model);
        let x = corrected.tools()[0].expected_error.unwrap();
        assert!((x.pos_mm - 0.3).abs() < 1e-12, "{x:?}");
        assert!((x.rot_deg - 0.1).abs() < 1e-12, "{x:?}");
        assert_eq!(corrected.tools()[1].expected_error, None);
    }
}
