//! Command-line interface: clap definitions (argv level) and dispatch.
//!
//! One file per subcommand; adding one is a file, a variant and a match arm.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;
use crate::stages::registry;

pub mod clean;
mod cohort;
mod deck;
mod dicom;
mod eval;
pub mod exec_job;
mod import_torch;
mod phantom;
pub mod report;
pub mod run;
pub mod status;
pub mod submit;
mod template;
mod train;
pub mod validate;

/// Cardiac CT cohorts to simulation-ready TAVR meshes and Abaqus decks.
#[derive(Debug, Parser)]
#[command(name = "pipeline", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Check a cohort file and its inputs without running anything.
    Validate(validate::ValidateArgs),
    /// Plan and run every study × stage of a cohort (resumes; re-runs only what changed).
    Run(run::RunArgs),
    /// Show what is done, pending or failed for a cohort.
    Status(status::StatusArgs),
    /// Write the cohort QC report (runs/latest/report.html): table, plots, pictures, flags.
    Report(report::ReportArgs),
    /// Remove temp leftovers and store entries the cohort no longer uses.
    Clean(clean::CleanArgs),
    /// Template bundle tools.
    #[command(subcommand)]
    Template(template::TemplateCmd),
    /// Table-I metrics of a run against truth meshes, with two baselines.
    Eval(eval::EvalArgs),
    /// Train the heart net on a cohort with truth meshes (resumable).
    Train(train::TrainArgs),
    /// Average weight files of one net (e.g. checkpoints of one training run) into one.
    AverageWeights(train::AverageArgs),
    /// Generate a synthetic CT cohort with ground truth (demo, test and training data).
    Phantom(phantom::PhantomArgs),
    /// Convert a reference DeepCarve PyTorch checkpoint to burnpack (`.bpk`).
    ImportTorch(import_torch::ImportTorchArgs),
    /// Write a TAVR deck for one mesh (the generator alone, outside a cohort run).
    Deck(deck::DeckArgs),
    /// TetGen worker: one crash-isolated tetrahedralisation (spawned by `ca_mesh`).
    #[command(hide = true)]
    TetgenWorker,
    /// Worker entry: run one job from a spec file (used by `run` and by Slurm tasks).
    #[command(hide = true)]
    ExecJob(exec_job::ExecJobArgs),
    /// DICOM tools: `dicom ls DIR` lists a tree's series (headers only).
    #[command(subcommand)]
    Dicom(dicom::DicomCmd),
    /// Cohort tools: `cohort import DIR --out cohort.yaml` writes a cohort from a DICOM tree.
    #[command(subcommand)]
    Cohort(cohort::CohortCmd),
    /// Submit the cohort to Slurm: one array per stage group, chained per study.
    Submit(submit::SubmitArgs),
    /// Slurm array-task worker: one study's jobs of one stage group.
    #[command(hide = true)]
    ExecTask(submit::ExecTaskArgs),
}

/// Entry point called by `main`.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::TetgenWorker => return tavr_tetgen_sys::worker_main(),
        Command::Deck(args) => deck::run(&args),
        Command::Validate(args) => validate::run(&args, registry()),
        Command::Run(args) => run::run(&args, registry()),
        Command::Status(args) => status::run(&args, registry()),
        Command::Report(args) => report::run(&args, registry()),
        Command::Clean(args) => clean::run(&args, registry()),
        Command::Template(cmd) => template::run(cmd),
        Command::Phantom(args) => phantom::run(&args),
        Command::Dicom(cmd) => dicom::run(cmd),
        Command::Cohort(cmd) => cohort::run(cmd),
        Command::Train(args) => train::run(&args),
        Command::AverageWeights(args) => train::average(&args),
        Command::Eval(args) => eval::run(&args),
        Command::ImportTorch(args) => import_torch::run(&args),
        Command::ExecJob(args) => exec_job::run(&args, registry()),
        Command::Submit(args) => submit::run(&args, registry()),
        Command::ExecTask(args) => submit::exec_task(&args, registry()),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(err) => {
            eprintln!("error: {err:#}");
            let code = err
                .downcast_ref::<ExpectedError>()
                .map_or(PipelineExitCode::INTERNAL, ExpectedError::exit_code);
            ExitCode::from(code)
        }
    }
}
