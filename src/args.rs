//! Argument groups that several commands share, flattened into their `Args` with
//! `#[command(flatten)]`.

use anyhow::Context;
use emcal_calib::pairing::parse_em_tool;
use emcal_calib::{ModelChoice, PairingChoice, parse_handle};
use emcal_math::registration::SensorKind;
use emcal_sim::Scenario;
use std::path::PathBuf;

/// The tool-pairing flags (`fit`, `eval`).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct PairingArgs {
    /// EM sensor port handle on /aurora/frames (two hex digits, e.g. 0A), optionally with the
    /// sensor's kind: 0A:5dof for a 5DOF sensor (position and axis calibrated and corrected, its
    /// reported roll kept), 0A:6dof (the default for a fit; for eval, the calibration's).
    /// Repeat it for several sensors on one calibration body: `fit` registers each (one F_B per
    /// sensor in the file) and fits one field from all of them; `eval` and `check` take the first.
    /// Default: auto-paired.
    #[arg(long, value_name = "HANDLE[:KIND]", value_parser = parse_em_tool)]
    pub em_tool: Vec<(u8, Option<SensorKind>)>,
    /// Reference body on the calibration object, on /reference/frames (hex). Default: auto-paired.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub ref_tool: Option<u8>,
    /// Reference body fixed to the field generator (hex): F_OT = T_base⁻¹ · T_tool.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub ref_base: Option<u8>,
}

impl From<PairingArgs> for PairingChoice {
    fn from(a: PairingArgs) -> PairingChoice {
        PairingChoice {
            em_tool: a.em_tool.first().map(|t| t.0),
            em_kind: a.em_tool.first().and_then(|t| t.1),
            more_em_tools: a.em_tool.iter().skip(1).copied().collect(),
            ref_tool: a.ref_tool,
            ref_base: a.ref_base,
        }
    }
}

/// The error-model flag (`fit`, `demo`).
#[derive(Clone, Copy, Debug, clap::Args)]
pub struct ModelArgs {
    /// The error model: bernstein:N (N = 1..8), kdtree, kdtree:key=value,..., or auto (chosen by
    /// 5-fold cross-validation with contiguous time blocks).
    #[arg(long, default_value = "auto", value_name = "M", value_parser = parse_model)]
    pub model: ModelChoice,
}

fn parse_model(s: &str) -> Result<ModelChoice, String> {
    s.parse()
}

/// The `--json` flag (`fit`, `eval`, `correct`, `demo`).
#[derive(Clone, Copy, Debug, clap::Args)]
pub struct JsonArgs {
    /// Print the results as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

impl JsonArgs {
    /// Prints `value` as pretty JSON on stdout, keys in the order of a JSON object
    /// (`serde_json::Value`: sorted), as every `--json` of emcal has printed them.
    pub fn print<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
        let v = serde_json::to_value(value)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
        Ok(())
    }
}

/// `--scenario FILE` and `--seed N`: the simulated lab (`emcal sim`; `demo` and `simulate-log`
/// take the same two flags).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ScenarioArgs {
    /// Scenario file (TOML, docs/scenario.md): field, trajectory, tools, noise, rates, latency.
    /// Without it the default scenario is used.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Overrides the scenario's seed.
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
}

impl ScenarioArgs {
    /// The scenario file if one was given, else `default()`, with `--seed` applied.
    pub fn load_or(&self, default: impl FnOnce() -> Scenario) -> anyhow::Result<Scenario> {
        let mut scenario = match &self.scenario {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("cannot read the scenario {}", path.display()))?;
                Scenario::from_toml_str(&text)
                    .with_context(|| format!("scenario {}", path.display()))?
            }
            None => default(),
        };
        if let Some(seed) = self.seed {
            scenario.seed = seed;
        }
        Ok(scenario)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_seed_overrides_the_default_scenario() {
        let args = ScenarioArgs {
            scenario: None,
            seed: Some(99),
        };
        assert_eq!(args.load_or(Scenario::default).unwrap().seed, 99);
        let missing = ScenarioArgs {
            scenario: Some(PathBuf::from("/nonexistent/scenario.toml")),
            seed: None,
        };
        let e = format!("{:#}", missing.load_or(Scenario::default).unwrap_err());
        assert!(e.contains("cannot read the scenario"), "{e}");
    }
}
