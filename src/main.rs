//! `ljepa`: the command line over the libero-jepa library.

use clap::{Parser, Subcommand};
use libero_jepa::commands::{self, encode::EncodeArgs, inspect::InspectArgs};
use libero_jepa::commands::{extract::ExtractArgs, synth::SynthArgs};
use libero_jepa::commands::{predict::PredictArgs, report::ReportArgs, rollout::RolloutArgs};

#[derive(Parser)]
#[command(
    name = "ljepa",
    version,
    about = "Object-centric JEPA world models for robot manipulation, on candle"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Encode a clip into slots with an exported VideoSAUR encoder
    Encode(EncodeArgs),
    /// Show the kind, configuration and tensors of an exported file
    Inspect(InspectArgs),
    /// Write small LIBERO-schema demo files from a procedural pushing scene
    Synth(SynthArgs),
    /// Encode every demo of a LIBERO data folder into slot files (resumable, shardable)
    Extract(ExtractArgs),
    /// Development: the resumable training loop on a toy model
    #[command(hide = true)]
    ToyTrain(commands::toy_train::ToyTrainArgs),
    /// Predict the next frames' tokens with an exported C-JEPA predictor
    Predict(PredictArgs),
    /// Action-sensitivity report: GT / Zero / Random rollouts, the GT-Zero gap, persistence
    Report(ReportArgs),
    /// Predicted slot trajectories for a split, under one action condition
    Rollout(RolloutArgs),
    /// Fine-tune a predictor on extracted slots (contrastive action loss and its baselines)
    Finetune(commands::finetune::FinetuneArgs),
}

fn main() {
    commands::init_logging();
    // candle allocates a fresh buffer per op; keeping freed heap memory avoids a page-fault storm
    // (-15 to -25 % CPU in extraction and rollouts, benches/README.md). LJEPA_NO_MALLOPT=1 opts out.
    if std::env::var_os("LJEPA_NO_MALLOPT").is_none() {
        ljepa_kernels::keep_freed_memory();
    }
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Encode(a) => commands::encode::run(a),
        Command::Inspect(a) => commands::inspect::run(a),
        Command::Synth(a) => commands::synth::run(a),
        Command::Extract(a) => commands::extract::run(a),
        Command::ToyTrain(a) => commands::toy_train::run(a),
        Command::Predict(a) => commands::predict::run(a),
        Command::Report(a) => commands::report::run(a),
        Command::Rollout(a) => commands::rollout::run(a),
        Command::Finetune(a) => commands::finetune::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
