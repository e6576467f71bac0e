//! `ljepa`: the command line over the libero-jepa library. This binary owns the CLI (clap
//! argument structs, one file per subcommand); each subcommand parses and validates its options,
//! then calls the library.

// Flag help is written with shapes like `[B,N,D]`, which rustdoc would read as links.
#![allow(rustdoc::broken_intra_doc_links)]

mod aloe;
mod dtype_arg;
mod encode;
mod extract;
mod figures;
mod finetune;
mod help_markdown;
mod inspect;
mod logging;
mod plan;
mod plan_args;
mod plan_eval;
mod predict;
mod report;
mod robomimic;
mod rollout;
mod study;
mod sweep;
mod synth;

use clap::{Parser, Subcommand};
use libero_jepa::util::Choice;

/// clap's parser for a library [`Choice`]: the names are listed in `--help` and in the error.
fn choice<T: Choice + Clone + Send + Sync>() -> impl clap::builder::TypedValueParser<Value = T> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(T::CHOICES.iter().map(|c| c.0))
        .try_map(|s| T::from_name(&s).ok_or_else(|| format!("{s}: not one of the accepted values")))
}
use encode::EncodeArgs;
use extract::ExtractArgs;
use inspect::InspectArgs;
use predict::PredictArgs;
use report::ReportArgs;
use rollout::RolloutArgs;
use synth::SynthArgs;

#[derive(Parser)]
#[command(
    name = "ljepa",
    version,
    about = "Object-centric JEPA world models for robot manipulation, on candle"
)]
pub(crate) struct Cli {
    /// Worker threads of the compute pool (0: rayon's choice, RAYON_NUM_THREADS or one per CPU); speed only, no number depends on it
    #[arg(long, global = true, value_name = "N")]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

// allow_negative_numbers: `--seed -1` is read as a value (and refused by its parser, naming
// the option), not as an unknown flag
// parsed once per process: the size difference between the variants costs nothing
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Encode a clip into slots with an exported VideoSAUR encoder
    #[command(allow_negative_numbers = true)]
    Encode(EncodeArgs),
    /// Show the kind, configuration and tensors of an exported file
    #[command(allow_negative_numbers = true)]
    Inspect(InspectArgs),
    /// Write small LIBERO-schema demo files from a procedural pushing scene
    #[command(allow_negative_numbers = true)]
    Synth(SynthArgs),
    /// Encode every demo of a LIBERO data folder into slot files (resumable, shardable)
    #[command(allow_negative_numbers = true)]
    Extract(ExtractArgs),
    /// Write extracted slots as an `obs/<key>` robomimic reads, in external-link sidecars of the LIBERO files
    Robomimic(robomimic::RobomimicArgs),
    /// Predict the next frames' tokens with an exported C-JEPA predictor
    #[command(allow_negative_numbers = true)]
    Predict(PredictArgs),
    /// Action-sensitivity report: GT / Zero / Random rollouts, the GT-Zero gap, persistence
    #[command(allow_negative_numbers = true)]
    Report(ReportArgs),
    /// Predicted slot trajectories for a split, under one action condition
    #[command(allow_negative_numbers = true)]
    Rollout(RolloutArgs),
    /// Fine-tune a predictor on extracted slots (contrastive action loss and its baselines)
    #[command(allow_negative_numbers = true)]
    Finetune(finetune::FinetuneArgs),
    /// The paper's Figure 2: one trajectory's frames, GT and predicted slot masks at each horizon
    #[command(allow_negative_numbers = true)]
    Figures(figures::FiguresArgs),
    /// The ALOE task-match head (the paper's Figure 3): `aloe train`
    Aloe(aloe::AloeArgs),
    /// Horizon sweep: task-match accuracy of a frozen ALOE head on partly predicted trajectories (Figure 3)
    #[command(allow_negative_numbers = true)]
    Sweep(sweep::SweepArgs),
    /// Planning in slot space: CEM toward a goal (`plan`), the planning cost of given candidates (`plan score`), offline evaluation (`plan eval`), the synthetic closed loop (`plan closed-loop`)
    #[command(allow_negative_numbers = true)]
    Plan(plan::PlanArgs),
    /// A study's data: the split manifest and its sets' demos (`study splits`), the leak check (`study check-leaks`)
    Study(study::StudyArgs),
    /// Print docs/cli.md's table of every command's flags (or rewrite it in a file)
    #[command(hide = true)]
    HelpMarkdown(help_markdown::HelpMarkdownArgs),
}

fn main() {
    logging::init_logging();
    let cli = Cli::parse();
    // candle allocates a fresh buffer per op (keeping freed heap memory avoids a page-fault
    // storm: -15 to -25 % CPU in extraction and rollouts, benches/README.md), and subnormal
    // operands cost a microcode assist each (7x on a fine-tuning step, docs/kernels.md §6); the
    // compute pool is built here, once, with --threads workers (parsing uses no thread of it)
    ljepa_kernels::prepare_process_on(cli.threads.unwrap_or(0));
    // every command but these runs matrix products, which would panic inside the gemm crate
    // on the CPUs this names (docs/kernels.md §6)
    let computes = !matches!(
        cli.command,
        Command::Inspect(_)
            | Command::Synth(_)
            | Command::Study(_)
            | Command::Robomimic(_)
            | Command::HelpMarkdown(_)
    );
    if let (true, Err(why)) = (computes, ljepa_kernels::cpu::gemm_crate_runs_here()) {
        eprintln!("error: {why}");
        std::process::exit(1);
    }
    let result = match &cli.command {
        Command::Encode(a) => encode::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Extract(a) => extract::run(a),
        Command::Robomimic(a) => robomimic::run(a),
        Command::Predict(a) => predict::run(a),
        Command::Report(a) => report::run(a),
        Command::Rollout(a) => rollout::run(a),
        Command::Finetune(a) => finetune::run(a),
        Command::Figures(a) => figures::run(a),
        Command::Aloe(a) => aloe::run(a),
        Command::Sweep(a) => sweep::run(a),
        Command::Plan(a) => plan::run(a),
        Command::Study(a) => study::run(a),
        Command::HelpMarkdown(a) => help_markdown::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
