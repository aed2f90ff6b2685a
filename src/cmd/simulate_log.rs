//! `emcal simulate-log`: synthetic session logs with their ground truth (`interfaces.md`).
//!
//! Writes `DIR/registration.mcap`, `DIR/calibration.mcap`, `DIR/validation.mcap` and
//! `DIR/truth.json`; each log is written by [`emcal_calib::simulate::write_session`] (its module
//! docs say what a log holds). The scenario format is `docs/scenario.md`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use emcal_calib::simulate::write_session;
use emcal_sim::scene::SessionTruth;
use emcal_sim::{Phase, Scenario, Scene};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Flags of `emcal simulate-log`.
#[derive(Debug, clap::Args)]
pub struct SimulateLogArgs {
    /// Directory to write registration.mcap, calibration.mcap, validation.mcap and truth.json
    /// into (created if missing; existing files of those names are replaced).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Scenario file (TOML, docs/scenario.md); the default scenario without it.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Seed of everything random (overrides the scenario's `seed`).
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
}

/// Runs `emcal simulate-log`.
pub fn run(args: SimulateLogArgs) -> anyhow::Result<ExitCode> {
    let mut scenario = match &args.scenario {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read the scenario {}", path.display()))?;
            Scenario::from_toml_str(&text)
                .with_context(|| format!("scenario {}", path.display()))?
        }
        None => Scenario::default(),
    };
    if let Some(seed) = args.seed {
        scenario.seed = seed;
    }
    let scene = Scene::new(&scenario, scenario.seed).context("invalid scenario")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create the output directory {}", args.out.display()))?;

    let started = Instant::now();
    let progress = Progress::new(&scene);
    let mut truth = scene.truth();
    for phase in Phase::ALL {
        let session = scene.simulate_session(phase);
        let path = args.out.join(format!("{}.mcap", phase.name()));
        let counts = write_session(&path, &scene, &session, &mut |n| progress.inc(n))
            .with_context(|| format!("cannot write {}", path.display()))?;
        truth.sessions.push(SessionTruth {
            phase,
            trajectory: scene.trajectory(phase).kind().name().to_owned(),
            start_ns: session.start_ns,
            duration_s: session.duration_s,
            em_frames: counts.em,
            reference_frames: counts.reference,
        });
        progress.println(format!(
            "wrote {} ({} EM frames, {} reference frames, {:.1} s)",
            path.display(),
            counts.em,
            counts.reference,
            session.duration_s
        ));
    }
    let truth_path = args.out.join("truth.json");
    let json = serde_json::to_string_pretty(&truth).context("cannot encode truth.json")?;
    std::fs::write(&truth_path, json + "\n")
        .with_context(|| format!("cannot write {}", truth_path.display()))?;
    progress.finish();
    println!("wrote {}", truth_path.display());
    tracing::info!("simulate-log took {:.2} s", started.elapsed().as_secs_f64());
    Ok(ExitCode::SUCCESS)
}

/// A progress bar on stderr that only appears once the job has taken more than a second.
struct Progress {
    bar: ProgressBar,
    started: Instant,
    shown: std::cell::Cell<bool>,
}

impl Progress {
    fn new(scene: &Scene) -> Progress {
        let sc = scene.scenario();
        let total: f64 = Phase::ALL
            .iter()
            .map(|p| {
                let d = scene.trajectory(*p).duration_s();
                d * (sc.em.rate_hz + sc.reference.rate_hz)
            })
            .sum();
        let bar = ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::hidden());
        if let Ok(style) =
            ProgressStyle::with_template("{msg:>12} [{bar:40}] {percent:>3}% {elapsed}")
        {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_message("simulating");
        Progress {
            bar,
            started: Instant::now(),
            shown: std::cell::Cell::new(false),
        }
    }

    fn inc(&self, n: u64) {
        if !self.shown.get() && self.started.elapsed() > Duration::from_secs(1) {
            self.bar.set_draw_target(ProgressDrawTarget::stderr());
            self.shown.set(true);
        }
        self.bar.inc(n);
    }

    /// Prints a result line on stdout without tearing the bar.
    fn println(&self, line: String) {
        self.bar.suspend(|| println!("{line}"));
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
