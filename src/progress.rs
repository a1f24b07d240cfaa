//! Progress bars on standard error (hidden when it is not a terminal or with `--json`).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A bar counting `unit`s up to `total`.
pub fn bar(total: u64, message: &str, unit: &str, hidden: bool) -> ProgressBar {
    let bar = ProgressBar::new(total);
    if hidden {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    let template =
        format!("{{msg:24}} [{{bar:32}}] {{pos}}/{{len}} {unit} {{per_sec}} eta {{eta}}");
    bar.set_style(
        ProgressStyle::with_template(&template)
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(message.to_owned());
    bar
}

/// Turns `bar` into a spinner with `message`, for the part of a job whose length is unknown
/// (a fit after a scan).
pub fn busy(bar: &ProgressBar, message: &str) {
    bar.set_style(
        ProgressStyle::with_template("{msg:24} {spinner} {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    bar.set_message(message.to_owned());
    bar.enable_steady_tick(std::time::Duration::from_millis(120));
}
