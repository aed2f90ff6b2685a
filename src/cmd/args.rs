//! Argument groups shared by several subcommands (`#[command(flatten)]`), so a flag means the
//! same thing, with the same help, wherever it appears.

use std::path::PathBuf;

use anyhow::Context;
use emcal_sim::Scenario;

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
