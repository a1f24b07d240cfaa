//! `pokenet inspect`: what a recording holds.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use super::{print_json, print_text};

/// Options of `pokenet inspect`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording (`.mcap`).
    pub recording: PathBuf,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
    /// Write one synchronised frame set as PNG files into this folder (depth as 16-bit
    /// millimetres) to look at.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// The frame set `--png` writes (0 = the first).
    #[arg(long, default_value_t = 0, requires = "png")]
    pub frame: u64,
}

/// Runs `pokenet inspect`. A damaged file is reported as far as it reads, then the command fails
/// with an error that says how many frames were readable.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let report = pokenet_capture::inspect(&args.recording)
        .with_context(|| format!("inspecting {}", args.recording.display()))?;
    if args.json {
        print_json(&report)?;
    } else {
        print_text(&report.to_string())?;
    }
    if let Some(dir) = &args.png {
        export_pngs(args, dir)?;
    }
    if let Some(t) = &report.truncated {
        anyhow::bail!(
            "{} is {}: {} frames readable ({})",
            args.recording.display(),
            if t.corrupt { "corrupt" } else { "truncated" },
            t.readable_frames,
            t.reason
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn export_pngs(args: &Args, dir: &std::path::Path) -> anyhow::Result<()> {
    let take = pokenet_capture::Take::open(&args.recording)
        .with_context(|| format!("opening {}", args.recording.display()))?;
    let sets = take.frame_sets(&pokenet_capture::SyncOptions::default())?;
    let set = sets
        .into_iter()
        .nth(usize::try_from(args.frame).unwrap_or(usize::MAX))
        .with_context(|| {
            format!(
                "{} has no frame set {}",
                args.recording.display(),
                args.frame
            )
        })??;
    std::fs::create_dir_all(dir).with_context(|| format!("creating folder {}", dir.display()))?;
    for (stream, frame) in &set.frames {
        let path = dir.join(format!("{stream}_{:06}.png", args.frame));
        std::fs::write(&path, frame.image.to_png()?)
            .with_context(|| format!("writing {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
