//! `ljepa`: the command line over the libero-jepa library.

use clap::{Parser, Subcommand};
use libero_jepa::commands::{self, encode::EncodeArgs, inspect::InspectArgs};
use libero_jepa::commands::predict::PredictArgs;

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
    /// Predict the next frames' tokens with an exported C-JEPA predictor
    Predict(PredictArgs),
}

fn main() {
    commands::init_logging();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Encode(a) => commands::encode::run(a),
        Command::Inspect(a) => commands::inspect::run(a),
        Command::Predict(a) => commands::predict::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
