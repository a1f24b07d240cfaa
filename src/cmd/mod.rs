//! Subcommands, one file each.

use std::io::Write;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use serde::Serialize;

mod annotate;
mod bench;
mod bench_model;
mod calib;
mod capture;
mod corpus;
mod demo;
mod eval;
mod inspect;
mod predict;
mod sim;
mod train;

/// Every subcommand.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the whole pipeline on the virtual lab: record takes and inspect them.
    Demo(demo::Args),
    /// Simulate takes in the virtual lab: articulated objects or calibration boards.
    Sim(Box<sim::Args>),
    /// Report on a recording: streams, frames, duration, dropped frames, metadata.
    Inspect(inspect::Args),
    /// Annotation: label takes (tracking, joint fitting), in batches; fit plain pose tracks; evaluate.
    #[command(subcommand)]
    Annotate(annotate::Annotate),
    /// Calibration: print boards, calibrate camera intrinsics and the rig.
    #[command(subcommand)]
    Calib(calib::Calib),
    /// Record takes from cameras, list cameras, recover unfinished takes.
    #[command(subcommand)]
    Capture(capture::Capture),
    /// The labelled corpus: pack annotated takes into clips, merge shards, verify, count, export.
    #[command(subcommand)]
    Corpus(corpus::CorpusCmd),
    /// Train PokeNet on a corpus (checkpoints, metrics log, loss curves, resume).
    Train(Box<train::Args>),
    /// The official metrics of a trained PokeNet on a corpus split, per category.
    Eval(eval::Args),
    /// Predict the ordered joints of a clip with a trained PokeNet (JSON and URDF).
    Predict(predict::Args),
    /// Benchmarks that print a table of figures.
    #[command(subcommand)]
    Bench(bench::Bench),
}

/// Runs one subcommand.
pub fn run(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Demo(args) => demo::run(&args),
        Command::Sim(args) => sim::run(&args),
        Command::Inspect(args) => inspect::run(&args),
        Command::Annotate(annotate) => annotate::run(&annotate),
        Command::Calib(calib) => calib::run(&calib),
        Command::Capture(capture) => capture::run(&capture),
        Command::Corpus(corpus) => corpus::run(&corpus),
        Command::Train(args) => train::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Predict(args) => predict::run(&args),
        Command::Bench(bench) => bench::run(&bench),
    }
}

/// Reads a settings file: JSON when its name ends in `.json`, else YAML. `what` names it in
/// errors ("simulation settings", …).
pub fn read_settings<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    what: &str,
) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {what} {}", path.display()))?;
    if path.extension().is_some_and(|e| e == "json") {
        serde_json::from_str(&text)
            .with_context(|| format!("parsing JSON {what} {}", path.display()))
    } else {
        serde_yaml_ng::from_str(&text)
            .with_context(|| format!("parsing YAML {what} {}", path.display()))
    }
}

/// Prints a value as pretty JSON on standard output.
pub fn print_json<T: Serialize>(value: &T) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer_pretty(&mut out, value).context("writing JSON to standard output")?;
    writeln!(out).context("writing to standard output")?;
    Ok(())
}

/// Prints text on standard output.
pub fn print_text(text: &str) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes())
        .context("writing to standard output")?;
    Ok(())
}

/// A plain-text table with a header row.
pub fn table(header: &[&str], rows: Vec<Vec<String>>, right: &[usize]) -> String {
    let mut all = vec![header.iter().map(|s| (*s).to_owned()).collect::<Vec<_>>()];
    all.extend(rows);
    let mut s = String::new();
    // Writing into a String cannot fail.
    let _ = pokenet_capture::write_table(&mut s, &all, right);
    s
}
