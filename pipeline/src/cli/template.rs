//! `pipeline template build`: generate the procedural default template bundle;
//! `pipeline template deck`: generate (or check) a bundle's Abaqus template deck `tavr/`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use tavr_deck::TemplateDeckParams;
use tavr_deck::template_deck::{self, DIR};
use tavr_template::bundle::Bundle;
use tavr_template::{Resolution, bundle, procedural};

use crate::exit_codes::PipelineExitCode;

#[derive(Debug, Subcommand)]
pub enum TemplateCmd {
    /// Build the procedural default template bundle into a directory.
    ///
    /// The output is bit-for-bit reproducible: `fea_templates/default` (fine) and
    /// `fea_templates/default-coarse` (coarse) are this command's output.
    Build {
        /// Output directory (created; bundle files are replaced atomically).
        #[arg(long)]
        out: PathBuf,
        /// Mesh resolution: `coarse` (≈ 12k nodes, tests) or `fine` (≈ 110k nodes, production).
        #[arg(long, default_value = "coarse")]
        resolution: Resolution,
        /// Heart model folder that serves the bundle, relative to it, recorded as the manifest's
        /// `model:` (`fea_templates/default` is built with `--model ../default-coarse/model`).
        /// Without it a cohort naming the bundle and no `model:` uses the bundle's own `model/`.
        #[arg(long)]
        model: Option<String>,
    },
    /// Generate the Abaqus TAVR template deck `<bundle>/tavr/` (stent, crimper, materials,
    /// steps) that the deck stage swaps study nodes into.
    ///
    /// A pure function of the bundle: `fea_templates/*/tavr/` are this command's output, and
    /// `--check` verifies a committed one byte for byte without writing.
    Deck {
        /// Only compare with the committed deck; exit 96 when it is stale.
        #[arg(long)]
        check: bool,
        /// Bundle directories.
        #[arg(required = true)]
        bundles: Vec<PathBuf>,
    },
}

pub fn run(cmd: TemplateCmd) -> anyhow::Result<u8> {
    match cmd {
        TemplateCmd::Build {
            out,
            resolution,
            model,
        } => {
            let t = procedural::build(resolution);
            let q = tavr_mesh::quality::summary(&t.mesh);
            let manifest = bundle::write_bundle_with_model(&out, &t, model.as_deref())
                .with_context(|| {
                    format!(
                        "failed to write the template bundle into `{}`",
                        out.display()
                    )
                })?;
            println!(
                "wrote bundle `{}` to {}: {} nodes, {} elements, scaled Jacobian min {:.3} mean {:.3}, {} non-positive",
                manifest.name,
                out.display(),
                manifest.n_nodes,
                manifest.n_elements,
                q.min_scaled_jacobian(),
                q.mean_scaled_jacobian(),
                q.n_nonpositive(),
            );
            Ok(PipelineExitCode::OK)
        }
        TemplateCmd::Deck { check, bundles } => {
            let p = TemplateDeckParams::default();
            let mut stale = false;
            for dir in bundles {
                let b = Bundle::load(&dir)
                    .with_context(|| format!("failed to load the bundle `{}`", dir.display()))?;
                let tavr = dir.join(DIR);
                if check {
                    let current = template_deck::is_current(&b, &p)?;
                    println!(
                        "{}: {}",
                        tavr.display(),
                        if current {
                            "up to date"
                        } else {
                            "stale (run `pipeline template deck` on the bundle)"
                        }
                    );
                    stale |= !current;
                } else {
                    let m = template_deck::write(&b, &p)?;
                    println!(
                        "wrote {}: {} heart nodes, stent {} nodes / {} hexes, crimper {} nodes, {} keyword lines",
                        tavr.display(),
                        m.n_heart_nodes,
                        m.n_stent_nodes,
                        m.n_stent_elements,
                        m.n_crimper_nodes,
                        m.n_keyword_lines
                    );
                }
            }
            // A stale committed deck is an invalid input bundle.
            Ok(if stale {
                PipelineExitCode::CONFIG_INVALID
            } else {
                PipelineExitCode::OK
            })
        }
    }
}
